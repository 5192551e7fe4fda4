// Point clouds from PLY (ASCII, binary little- and big-endian) and XYZ text, read in the browser so the
// page can show a cloud before the server answers. The same reader decodes the server's answer, a binary
// PLY with x y z nx ny nz sharp sharp_probability (and whatever else it has, such as the `scan` of a
// multi-scan E57, skipped).
//
// A cloud is { count, positions: Float32Array(3n) or Float64Array(3n), normals?: Float32Array(3n),
// sharp?: Uint8Array(n), probability?: Float32Array(n) }. Positions are kept in double when the file has
// them so (the server's answer for a geo-referenced scan: x y z in the millions) and for XYZ text: f32's steps
// there are decimetres to half a metre, and the page subtracts the cloud's centre before it draws in f32.

const SCALARS = {
  char: ["getInt8", 1], int8: ["getInt8", 1],
  uchar: ["getUint8", 1], uint8: ["getUint8", 1],
  short: ["getInt16", 2], int16: ["getInt16", 2],
  ushort: ["getUint16", 2], uint16: ["getUint16", 2],
  int: ["getInt32", 4], int32: ["getInt32", 4],
  uint: ["getUint32", 4], uint32: ["getUint32", 4],
  float: ["getFloat32", 4], float32: ["getFloat32", 4],
  double: ["getFloat64", 8], float64: ["getFloat64", 8],
};

// Vertex properties the viewer uses, and where each goes in a cloud.
const WANTED = {
  x: ["positions", 0], y: ["positions", 1], z: ["positions", 2],
  nx: ["normals", 0], ny: ["normals", 1], nz: ["normals", 2],
  sharp: ["sharp", 0], sharp_probability: ["probability", 0],
};

export class CloudError extends Error {}

/** A cloud from a file's bytes: PLY when it starts with the PLY magic, XYZ text otherwise. */
export function parseCloud(bytes) {
  const magic = String.fromCharCode(...bytes.subarray(0, 3));
  const cloud = magic === "ply" ? parsePly(bytes) : parseXyz(bytes);
  if (cloud.count === 0) throw new CloudError("the file has no points");
  return cloud;
}

export function parsePly(bytes) {
  const { elements, encoding, bodyStart } = plyHeader(bytes);
  const vertex = elements.find((e) => e.name === "vertex");
  if (!vertex) throw new CloudError("PLY: no vertex element");
  for (const axis of ["x", "y", "z"]) {
    if (!vertex.properties.some((p) => p.name === axis && !p.list)) throw new CloudError(`PLY: no vertex property ${axis}`);
  }
  const cloud = allocate(vertex);
  const read = encoding === "ascii" ? readAscii : readBinary;
  read(bytes, bodyStart, elements, vertex, cloud, encoding === "binary_little_endian");
  return cloud;
}

function plyHeader(bytes) {
  // The header is ASCII and short; look for its end in the first 64 KiB.
  const head = new TextDecoder("latin1").decode(bytes.subarray(0, 65536));
  const end = /end_header[ \t]*\r?\n/.exec(head);
  if (!end) throw new CloudError("PLY: no end_header line");
  const lines = head.slice(0, end.index).split(/\r?\n/).map((l) => l.trim()).filter((l) => l !== "");
  let encoding = null;
  const elements = [];
  for (const line of lines.slice(1)) {
    const words = line.split(/\s+/);
    if (words[0] === "format") {
      encoding = words[1];
    } else if (words[0] === "element") {
      const count = Number(words[2]);
      if (!Number.isSafeInteger(count) || count < 0) throw new CloudError(`PLY: bad element count in "${line}"`);
      elements.push({ name: words[1], count, properties: [] });
    } else if (words[0] === "property") {
      const element = elements.at(-1);
      if (!element) throw new CloudError("PLY: a property before any element");
      const property = words[1] === "list"
        ? { name: words[4], list: true, countType: scalar(words[2]), itemType: scalar(words[3]) }
        : { name: words[2], list: false, type: scalar(words[1]) };
      element.properties.push(property);
    }
  }
  if (!["ascii", "binary_little_endian", "binary_big_endian"].includes(encoding)) {
    throw new CloudError(`PLY: unknown format ${encoding}`);
  }
  return { elements, encoding, bodyStart: end.index + end[0].length };
}

function scalar(name) {
  const type = SCALARS[name];
  if (!type) throw new CloudError(`PLY: unknown property type ${name}`);
  return type;
}

function allocate(vertex) {
  const n = vertex.count;
  const has = (name) => vertex.properties.some((p) => p.name === name && !p.list);
  const double = vertex.properties.some((p) => ["x", "y", "z"].includes(p.name) && !p.list && p.type[1] === 8);
  const cloud = { count: n, positions: double ? new Float64Array(3 * n) : new Float32Array(3 * n) };
  if (has("nx") && has("ny") && has("nz")) cloud.normals = new Float32Array(3 * n);
  if (has("sharp")) cloud.sharp = new Uint8Array(n);
  if (has("sharp_probability")) cloud.probability = new Float32Array(n);
  return cloud;
}

/** Where property `p` goes: vertex i's value is `array[i * stride + slot]`; null when the viewer ignores it. */
function target(cloud, p) {
  const wanted = !p.list && WANTED[p.name];
  if (!wanted || !cloud[wanted[0]]) return null;
  const [key, slot] = wanted;
  return { array: cloud[key], stride: key === "positions" || key === "normals" ? 3 : 1, slot };
}

function readBinary(bytes, start, elements, vertex, cloud, littleEndian) {
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  let at = start;
  const need = (size) => {
    if (at + size > bytes.byteLength) throw new CloudError("PLY: the file ends before its last element");
  };
  for (const element of elements) {
    if (element.properties.every((p) => !p.list)) {
      // Fixed-size records: check the whole element at once (a header can claim more than the file
      // holds), then read only the wanted properties at their offsets in each record.
      const stride = element.properties.reduce((s, p) => s + p.type[1], 0);
      need(element.count * stride);
      if (element === vertex) readRecords(view, at, stride, element, cloud, littleEndian);
      at += element.count * stride;
    } else {
      at = walkRecords(view, at, need, element, element === vertex ? cloud : null, littleEndian);
    }
    if (element === vertex) return;
  }
}

function readRecords(view, start, stride, element, cloud, littleEndian) {
  let offset = 0;
  const reads = [];
  for (const p of element.properties) {
    const t = target(cloud, p);
    if (t) reads.push({ ...t, offset, get: DataView.prototype[p.type[0]] });
    offset += p.type[1];
  }
  for (const r of reads) {
    for (let i = 0, at = start + r.offset; i < element.count; i++, at += stride) {
      r.array[i * r.stride + r.slot] = r.get.call(view, at, littleEndian);
    }
  }
}

/** Records with lists, one value at a time; returns where the element ends. */
function walkRecords(view, at, need, element, cloud, littleEndian) {
  const targets = element.properties.map((p) => cloud && target(cloud, p));
  for (let i = 0; i < element.count; i++) {
    element.properties.forEach((p, k) => {
      if (p.list) {
        need(p.countType[1]);
        const items = view[p.countType[0]](at, littleEndian);
        at += p.countType[1];
        need(items * p.itemType[1]);
        at += items * p.itemType[1];
        return;
      }
      need(p.type[1]);
      const t = targets[k];
      if (t) t.array[i * t.stride + t.slot] = view[p.type[0]](at, littleEndian);
      at += p.type[1];
    });
  }
  return at;
}

function readAscii(bytes, start, elements, vertex, cloud) {
  const text = new TextDecoder().decode(bytes.subarray(start));
  const tokens = text.split(/\s+/).filter((t) => t !== "");
  let at = 0;
  const next = () => {
    if (at >= tokens.length) throw new CloudError("PLY: the file ends before its last element");
    const value = Number(tokens[at++]);
    if (Number.isNaN(value) && tokens[at - 1].toLowerCase() !== "nan") {
      throw new CloudError(`PLY: "${tokens[at - 1].slice(0, 32)}" is not a number`);
    }
    return value;
  };
  for (const element of elements) {
    const targets = element === vertex ? element.properties.map((p) => target(cloud, p)) : [];
    for (let i = 0; i < element.count; i++) {
      element.properties.forEach((p, k) => {
        if (p.list) {
          const items = next();
          for (let j = 0; j < items; j++) next();
          return;
        }
        const value = next();
        const t = targets[k];
        if (t) t.array[i * t.stride + t.slot] = value;
      });
    }
    if (element === vertex) return;
  }
}

/** One point a line, `x y z` separated by spaces, tabs or commas; extra columns, blank lines and `#` comments ignored. */
export function parseXyz(bytes) {
  let text;
  try {
    text = new TextDecoder("utf-8", { fatal: true }).decode(bytes);
  } catch {
    throw new CloudError("not a PLY file, and not XYZ text (not UTF-8)");
  }
  const values = [];
  const lines = text.split("\n");
  for (let n = 0; n < lines.length; n++) {
    const line = lines[n].trim();
    if (line === "" || line.startsWith("#")) continue;
    const fields = line.split(/[\s,]+/);
    if (fields.length < 3) throw new CloudError(`XYZ: line ${n + 1} has ${fields.length} values, expected at least 3`);
    for (let k = 0; k < 3; k++) {
      const value = Number(fields[k]);
      if (fields[k] === "" || Number.isNaN(value)) throw new CloudError(`XYZ: line ${n + 1}: "${fields[k].slice(0, 32)}" is not a number`);
      values.push(value);
    }
  }
  return { count: values.length / 3, positions: Float64Array.from(values) };
}
