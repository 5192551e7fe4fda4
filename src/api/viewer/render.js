// A small WebGL 1 renderer for one cloud: round points with per-point colour and size, and optional normal
// glyphs (a short segment from each point along its normal). Points farther away are drawn darker, which
// is what gives a flat-shaded cloud its depth. WebGL 1 because every browser and headless Chromium's
// software rasteriser have it, and points and lines need nothing more.

const VERTEX = `
attribute vec3 position;
attribute vec3 colour;
attribute float size;
uniform mat4 viewProjection;
uniform float pointSize;
uniform vec2 depth; // view distances drawn at full and at darkest brightness
varying vec3 shade;
void main() {
  gl_Position = viewProjection * vec4(position, 1.0);
  gl_PointSize = pointSize * size;
  float far = clamp((gl_Position.w - depth.x) / (depth.y - depth.x), 0.0, 1.0);
  shade = colour * mix(1.0, 0.45, far);
}`;

const POINT_FRAGMENT = `
precision mediump float;
varying vec3 shade;
void main() {
  vec2 c = gl_PointCoord - 0.5;
  if (dot(c, c) > 0.25) discard;
  gl_FragColor = vec4(shade, 1.0);
}`;

const LINE_FRAGMENT = `
precision mediump float;
varying vec3 shade;
void main() { gl_FragColor = vec4(shade, 1.0); }`;

export const BACKGROUND = [0.082, 0.094, 0.114];
const GLYPH_COLOUR = [0.7, 0.72, 0.76];
// In the unit ball the cloud is scaled into: 2.5 % of its radius.
const GLYPH_LENGTH = 0.025;

export class Renderer {
  constructor(canvas) {
    const gl = canvas.getContext("webgl", { antialias: true });
    if (!gl) throw new Error("this browser has no WebGL");
    this.gl = gl;
    this.canvas = canvas;
    this.points = program(gl, VERTEX, POINT_FRAGMENT);
    this.lines = program(gl, VERTEX, LINE_FRAGMENT);
    this.buffers = { position: gl.createBuffer(), colour: gl.createBuffer(), size: gl.createBuffer(), glyphs: gl.createBuffer() };
    this.count = 0;
    this.glyphCount = 0;
    this.maxPointSize = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE)[1];
    gl.enable(gl.DEPTH_TEST);
  }

  /** New geometry: `positions` in the unit ball, `normals` (or null) for the glyphs. */
  setCloud(positions, normals) {
    const gl = this.gl;
    this.count = positions.length / 3;
    upload(gl, this.buffers.position, positions);
    this.glyphCount = 0;
    if (normals) {
      const glyphs = new Float32Array(positions.length * 2);
      for (let i = 0; i < this.count; i++) {
        for (let c = 0; c < 3; c++) {
          glyphs[6 * i + c] = positions[3 * i + c];
          glyphs[6 * i + 3 + c] = positions[3 * i + c] + GLYPH_LENGTH * normals[3 * i + c];
        }
      }
      upload(gl, this.buffers.glyphs, glyphs);
      this.glyphCount = 2 * this.count;
    }
  }

  setColours(colours, sizes) {
    upload(this.gl, this.buffers.colour, colours);
    upload(this.gl, this.buffers.size, sizes);
  }

  /** Draw with `camera`; `pointSize` in CSS pixels. */
  draw(camera, { pointSize, glyphs }) {
    const gl = this.gl;
    const ratio = window.devicePixelRatio || 1;
    const width = Math.max(1, Math.round(this.canvas.clientWidth * ratio));
    const height = Math.max(1, Math.round(this.canvas.clientHeight * ratio));
    if (this.canvas.width !== width || this.canvas.height !== height) {
      this.canvas.width = width;
      this.canvas.height = height;
    }
    gl.viewport(0, 0, width, height);
    gl.clearColor(...BACKGROUND, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (this.count === 0) return;

    const viewProjection = camera.viewProjection(width / height);
    const depth = [camera.distance - 1, camera.distance + 1];
    gl.useProgram(this.points.program);
    setUniforms(gl, this.points, viewProjection, depth, Math.min(pointSize * ratio, this.maxPointSize));
    attribute(gl, this.points, "position", this.buffers.position, 3);
    attribute(gl, this.points, "colour", this.buffers.colour, 3);
    attribute(gl, this.points, "size", this.buffers.size, 1);
    gl.drawArrays(gl.POINTS, 0, this.count);

    if (glyphs && this.glyphCount > 0) {
      gl.useProgram(this.lines.program);
      setUniforms(gl, this.lines, viewProjection, depth, 1);
      attribute(gl, this.lines, "position", this.buffers.glyphs, 3);
      // One colour and size for every glyph: constant attributes rather than arrays.
      gl.disableVertexAttribArray(this.lines.attributes.colour);
      gl.vertexAttrib3f(this.lines.attributes.colour, ...GLYPH_COLOUR);
      gl.disableVertexAttribArray(this.lines.attributes.size);
      gl.vertexAttrib1f(this.lines.attributes.size, 1);
      gl.drawArrays(gl.LINES, 0, this.glyphCount);
    }
  }
}

function program(gl, vertexSource, fragmentSource) {
  const shader = (type, source) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, source);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(s)}`);
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, shader(gl.VERTEX_SHADER, vertexSource));
  gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fragmentSource));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`shader program: ${gl.getProgramInfoLog(p)}`);
  const attributes = {};
  for (const name of ["position", "colour", "size"]) attributes[name] = gl.getAttribLocation(p, name);
  const uniforms = {};
  for (const name of ["viewProjection", "pointSize", "depth"]) uniforms[name] = gl.getUniformLocation(p, name);
  return { program: p, attributes, uniforms };
}

function setUniforms(gl, p, viewProjection, depth, pointSize) {
  gl.uniformMatrix4fv(p.uniforms.viewProjection, false, viewProjection);
  gl.uniform2f(p.uniforms.depth, depth[0], depth[1]);
  gl.uniform1f(p.uniforms.pointSize, pointSize);
}

function attribute(gl, p, name, buffer, size) {
  const location = p.attributes[name];
  gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
  gl.enableVertexAttribArray(location);
  gl.vertexAttribPointer(location, size, gl.FLOAT, false, 0, 0);
}

function upload(gl, buffer, data) {
  gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
  gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
}
