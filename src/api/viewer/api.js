// The server's own HTTP API, as any client calls it. Clouds travel binary both ways: little-endian f32
// x,y,z triples up (12 bytes a point) and a binary PLY down (29), where JSON would take several times that.
// Scanner files (E57, LAS/LAZ, PCD) go up as they are, for the server to read: it knows their formats, their
// poses and large coordinates, and can give the file back whole with the predictions added.
// URLs are relative to the page, so the viewer also works behind a proxy that serves geoattn under a prefix.

/** A refusal from the server, with its stable error kind (`unauthorized`, `non_finite`, ...). */
export class ApiError extends Error {
  constructor(status, kind, message) {
    super(message);
    this.status = status;
    this.kind = kind;
  }
}

function headers(key, extra = {}) {
  const all = { ...extra };
  if (key) all.Authorization = `Bearer ${key}`;
  return all;
}

async function refusal(response) {
  let kind = `http_${response.status}`;
  let message = `${response.status} ${response.statusText}`;
  try {
    const body = await response.json();
    kind = body.error.kind;
    message = body.error.message;
  } catch {
    // Not the server's error body (a proxy's page, say): the status line is all there is.
  }
  return new ApiError(response.status, kind, message);
}

// Typed arrays use the machine's byte order; the server reads little-endian.
const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

function littleEndianBytes(values) {
  if (LITTLE_ENDIAN) return values;
  const out = new DataView(new ArrayBuffer(values.length * 4));
  values.forEach((v, i) => out.setFloat32(4 * i, v, true));
  return out.buffer;
}

const PLY = "application/x-ply";

/**
 * The scanner formats the server reads and writes, by file extension: the media type, and the name a
 * download button gives the format.
 */
export const SCANNER_FILES = {
  e57: { type: "model/e57", label: "E57" },
  las: { type: "application/vnd.las", label: "LAS" },
  laz: { type: "application/vnd.laszip", label: "LAZ" },
  pcd: { type: "application/x-pcd", label: "PCD" },
};

/** The scanner format of a file called `name` (its extension), or null. */
export function scannerFormat(name) {
  const extension = /\.([^.]+)$/.exec(name)?.[1].toLowerCase();
  return Object.hasOwn(SCANNER_FILES, extension ?? "") ? { extension, ...SCANNER_FILES[extension] } : null;
}

async function post(body, contentType, accept, { model, outputs, orient, key }) {
  const query = new URLSearchParams({ model, outputs: outputs.join(","), orient });
  const response = await fetch(`v1/predict?${query}`, {
    method: "POST",
    headers: headers(key, { "Content-Type": contentType, Accept: accept }),
    body,
  });
  if (!response.ok) throw await refusal(response);
  return new Uint8Array(await response.arrayBuffer());
}

/**
 * Predict for `positions` (Float32Array of x,y,z). `orient` is `none`, `consistent` or `viewpoint:x,y,z`.
 * Returns the answer's PLY bytes.
 */
export async function predict(positions, options) {
  return post(littleEndianBytes(positions), "application/octet-stream", PLY, options);
}

/**
 * Predict for a scanner file's `bytes`, sent as they are (`format` from `scannerFormat`). Returns the
 * answer's bytes in `accept`'s format: PLY to draw, or the file's own type for the file back whole.
 */
export async function predictFile(bytes, format, options, accept = PLY) {
  return post(bytes, format.type, accept, options);
}

/** The served models' names and outputs, or null when the server will not say (no key yet, say). */
export async function models(key) {
  try {
    const response = await fetch("v1/models", { headers: headers(key) });
    if (!response.ok) return null;
    const body = await response.json();
    return body.models.map((m) => ({ name: m.name, outputs: m.outputs }));
  } catch {
    return null;
  }
}
