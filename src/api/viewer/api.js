// The server's own HTTP API, as any client calls it. Clouds travel binary both ways: little-endian f32
// x,y,z triples up (12 bytes a point) and a binary PLY down (29), where JSON would take several times that.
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

/**
 * Predict for `positions` (Float32Array of x,y,z). `orient` is `none`, `consistent` or `viewpoint:x,y,z`.
 * Returns the answer's PLY bytes.
 */
export async function predict(positions, { model, outputs, orient, key }) {
  const query = new URLSearchParams({ model, outputs: outputs.join(","), orient });
  const response = await fetch(`v1/predict?${query}`, {
    method: "POST",
    headers: headers(key, { "Content-Type": "application/octet-stream", Accept: "application/x-ply" }),
    body: littleEndianBytes(positions),
  });
  if (!response.ok) throw await refusal(response);
  return new Uint8Array(await response.arrayBuffer());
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
