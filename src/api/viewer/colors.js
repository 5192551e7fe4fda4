// Per-point colours and sizes for what the user chose to see.

const PLAIN = [0.78, 0.8, 0.84];
// Off the sphere of normal colours (n / 2 + 1/2 is never this saturated), so it cannot be mistaken for one.
const SHARP = [1.0, 0.06, 0.1];
// Sharp points are drawn this much larger, so thin feature lines stay visible among the rest.
const SHARP_SIZE = 1.4;

// Moreland's cool-warm: diverging about 0.5, the probability where a point turns sharp, readable by
// colour-blind viewers, and light enough at both ends to show on the dark background.
const RAMP = [
  [0.23, 0.299, 0.754],
  [0.865, 0.865, 0.865],
  [0.706, 0.016, 0.15],
];

function ramp(t, out, i) {
  const x = Math.min(Math.max(t, 0), 1) * (RAMP.length - 1);
  const k = Math.min(Math.floor(x), RAMP.length - 2);
  const f = x - k;
  for (let c = 0; c < 3; c++) out[3 * i + c] = RAMP[k][c] + f * (RAMP[k + 1][c] - RAMP[k][c]);
}

/** Which colourings `cloud` can show: normals and sharp probability only once predicted. */
export function available(cloud) {
  return { normal: !!cloud.normals, sharp: !!cloud.probability, plain: true };
}

/**
 * `{ colours: Float32Array(3n), sizes: Float32Array(n) }` for `mode` (`normal`, `sharp` or `plain`); with
 * `highlight`, points the server labelled sharp are enlarged and, outside the probability ramp, coloured.
 */
export function colourCloud(cloud, mode, highlight) {
  const n = cloud.count;
  const colours = new Float32Array(3 * n);
  const sizes = new Float32Array(n).fill(1);
  for (let i = 0; i < n; i++) {
    if (mode === "normal" && cloud.normals) {
      // n / 2 + 1/2: each axis to a channel, so faces facing one way share a colour.
      for (let c = 0; c < 3; c++) colours[3 * i + c] = 0.5 + 0.5 * cloud.normals[3 * i + c];
    } else if (mode === "sharp" && cloud.probability) {
      ramp(cloud.probability[i], colours, i);
    } else {
      colours.set(PLAIN, 3 * i);
    }
    if (highlight && cloud.sharp && cloud.sharp[i]) {
      sizes[i] = SHARP_SIZE;
      if (mode !== "sharp") colours.set(SHARP, 3 * i);
    }
  }
  return { colours, sizes };
}
