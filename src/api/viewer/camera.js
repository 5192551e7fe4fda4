// An orbit camera around a cloud scaled into the unit ball: yaw and pitch about a target, a distance from
// it, and the mouse to change them. Matrices are column-major Float32Arrays, as WebGL takes them.

const FOV = Math.PI / 4;
const HOME = { yaw: 0.6, pitch: 0.45, distance: 2.5 };

export class OrbitCamera {
  constructor() {
    this.reset();
  }

  reset() {
    Object.assign(this, HOME);
    this.target = [0, 0, 0];
  }

  eye() {
    const c = Math.cos(this.pitch);
    return [
      this.target[0] + this.distance * c * Math.sin(this.yaw),
      this.target[1] + this.distance * Math.sin(this.pitch),
      this.target[2] + this.distance * c * Math.cos(this.yaw),
    ];
  }

  /** The camera's right and up axes, for panning. */
  axes() {
    const right = [Math.cos(this.yaw), 0, -Math.sin(this.yaw)];
    const s = Math.sin(this.pitch);
    const up = [-s * Math.sin(this.yaw), Math.cos(this.pitch), -s * Math.cos(this.yaw)];
    return { right, up };
  }

  orbit(dx, dy) {
    this.yaw -= dx * 0.01;
    // Short of the poles, where the up vector would flip.
    this.pitch = Math.min(Math.max(this.pitch + dy * 0.01, -1.55), 1.55);
  }

  pan(dx, dy, height) {
    const { right, up } = this.axes();
    const perPixel = (2 * this.distance * Math.tan(FOV / 2)) / height;
    for (let c = 0; c < 3; c++) this.target[c] += (-dx * right[c] + dy * up[c]) * perPixel;
  }

  zoom(steps) {
    this.distance = Math.min(Math.max(this.distance * Math.exp(steps * 0.0015), 0.05), 50);
  }

  /** Projection times view, for a viewport of `aspect` (width / height). */
  viewProjection(aspect) {
    // The cloud fits in the unit ball around the origin: clip planes just around it keep depth precision.
    const far = this.distance + 1.5 + length(this.target);
    const near = Math.max(far - 3 - 2 * length(this.target), this.distance * 0.01);
    return multiply(perspective(FOV, aspect, near, far), lookAt(this.eye(), this.target, [0, 1, 0]));
  }
}

/** Mouse and wheel on `canvas` move `camera`; `changed` is called after each move. */
export function attachControls(canvas, camera, changed) {
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x;
    const dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan) camera.pan(dx, dy, canvas.clientHeight);
    else camera.orbit(dx, dy);
    changed();
  });
  const end = () => { drag = null; };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    // Lines or pages on some mice, pixels on touchpads.
    const unit = e.deltaMode === 1 ? 30 : e.deltaMode === 2 ? 300 : 1;
    camera.zoom(e.deltaY * unit);
    changed();
  }, { passive: false });
  canvas.addEventListener("dblclick", () => {
    camera.reset();
    changed();
  });
}

function length(v) {
  return Math.hypot(v[0], v[1], v[2]);
}

function perspective(fov, aspect, near, far) {
  const f = 1 / Math.tan(fov / 2);
  const r = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * r, -1, 0, 0, 2 * far * near * r, 0]);
}

function lookAt(eye, target, up) {
  const z = normalize(sub(eye, target));
  const x = normalize(cross(up, z));
  const y = cross(z, x);
  return new Float32Array([
    x[0], y[0], z[0], 0,
    x[1], y[1], z[1], 0,
    x[2], y[2], z[2], 0,
    -dot(x, eye), -dot(y, eye), -dot(z, eye), 1,
  ]);
}

function multiply(a, b) {
  const out = new Float32Array(16);
  for (let col = 0; col < 4; col++) {
    for (let row = 0; row < 4; row++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + row] * b[col * 4 + k];
      out[col * 4 + row] = s;
    }
  }
  return out;
}

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const normalize = (v) => {
  const l = length(v) || 1;
  return [v[0] / l, v[1] / l, v[2] / l];
};
