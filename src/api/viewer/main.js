// The viewer page: load a cloud (a dropped or picked file, or a bundled demo), send it to /v1/predict,
// and show the answer. `<body data-status>` says where it stands — starting (until the controls are wired),
// idle, loading, loaded, predicting, done or error (with `data-error` the server's error kind) — for
// people and for the headless browser test.
//
// URL parameters: `demo=fandisk` loads the demo and predicts at once; `model`, `orient`, `colour` and
// `glyphs=1` preset the controls.

import { ApiError, models, predict } from "./api.js";
import { attachControls, OrbitCamera } from "./camera.js";
import { parseCloud, parsePly } from "./cloud.js";
import { available, colourCloud } from "./colors.js";
import { Renderer } from "./render.js";

const DEMOS = { fandisk: "viewer/demo/fandisk.ply" };

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const camera = new OrbitCamera();
const state = {
  name: null,
  input: null, // the cloud as loaded
  shown: null, // what is drawn: the input, or the server's answer for it
  frame: null, // centre and radius that map the cloud into the unit ball
  answer: null, // the answer's PLY bytes, for the download
  colour: params.get("colour") || "normal", // what the user asked for; shown when the cloud has it
  generation: 0, // bumped on every load, so a late answer for an earlier cloud is dropped
};
let renderer = null;

function setStatus(status, message = "", errorKind = null) {
  document.body.dataset.status = status;
  if (errorKind) document.body.dataset.error = errorKind;
  else delete document.body.dataset.error;
  $("message").textContent = message;
  $("message").classList.toggle("error", status === "error");
}

const ms = (t) => (t < 10 ? `${t.toFixed(1)} ms` : `${Math.round(t).toLocaleString("en")} ms`);
const size = (b) => (b < 1e6 ? `${(b / 1e3).toFixed(1)} kB` : `${(b / 1e6).toFixed(1)} MB`);

function stat(id, text) {
  $(id).textContent = text;
}

/** Centre and radius of `cloud`, and its positions moved into the unit ball (f32 loses far-off detail). */
function fit(cloud) {
  const p = cloud.positions;
  const lo = [Infinity, Infinity, Infinity];
  const hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < p.length; i += 3) {
    for (let c = 0; c < 3; c++) {
      lo[c] = Math.min(lo[c], p[i + c]);
      hi[c] = Math.max(hi[c], p[i + c]);
    }
  }
  const centre = lo.map((l, c) => (l + hi[c]) / 2);
  const radius = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2 || 1;
  return { centre, radius: Number.isFinite(radius) ? radius : 1 };
}

function unitPositions(cloud, frame) {
  const out = new Float32Array(cloud.positions.length);
  for (let i = 0; i < out.length; i++) out[i] = (cloud.positions[i] - frame.centre[i % 3]) / frame.radius;
  return out;
}

function show(cloud) {
  const t = performance.now();
  state.shown = cloud;
  renderer.setCloud(unitPositions(cloud, state.frame), cloud.normals || null);
  recolour();
  draw();
  return performance.now() - t;
}

function recolour() {
  const can = available(state.shown);
  const select = $("colour");
  for (const option of select.options) option.disabled = !can[option.value];
  select.value = can[state.colour] ? state.colour : ["sharp", "normal", "plain"].find((m) => can[m]);
  const { colours, sizes } = colourCloud(state.shown, select.value, $("highlight").checked);
  renderer.setColours(colours, sizes);
}

function draw() {
  renderer.draw(camera, { pointSize: Number($("size").value), glyphs: $("glyphs").checked });
}

let drawQueued = false;
function redraw() {
  if (!renderer || drawQueued) return;
  drawQueued = true;
  requestAnimationFrame(() => {
    drawQueued = false;
    draw();
  });
}

function load(name, bytes, readStarted) {
  let cloud;
  try {
    cloud = parseCloud(bytes);
  } catch (e) {
    setStatus("error", `Cannot read ${name}: ${e.message}`, "unreadable_file");
    return false;
  }
  state.generation++;
  state.name = name;
  state.input = cloud;
  state.answer = null;
  state.frame = fit(cloud);
  camera.reset();
  const drawn = show(cloud);
  stat("name", name);
  stat("points", cloud.count.toLocaleString("en"));
  $("points").dataset.count = cloud.count;
  for (const id of ["sharp-count", "answered-by", "t-request", "t-decode", "bytes"]) stat(id, "–");
  stat("t-read", ms(performance.now() - readStarted));
  stat("t-draw", ms(drawn));
  $("download").hidden = true;
  $("predict").disabled = false;
  setStatus("loaded", `${name}: ${cloud.count.toLocaleString("en")} points. Choose the options and predict.`);
  return true;
}

async function loadFile(file) {
  const started = performance.now();
  setStatus("loading", `Reading ${file.name}…`);
  load(file.name, new Uint8Array(await file.arrayBuffer()), started);
}

async function loadDemo(name) {
  const url = DEMOS[name];
  if (!url) {
    setStatus("error", `No demo called "${name}" (there is: ${Object.keys(DEMOS).join(", ")})`, "unknown_demo");
    return;
  }
  const started = performance.now();
  setStatus("loading", `Loading the ${name} demo…`);
  const response = await fetch(url);
  if (!response.ok) {
    setStatus("error", `The demo did not load: ${response.status}`, `http_${response.status}`);
    return;
  }
  if (load(`${name} (demo)`, new Uint8Array(await response.arrayBuffer()), started)) await runPredict();
}

function options() {
  const outputs = [];
  if ($("out-normals").checked) outputs.push("normals");
  if ($("out-sharp").checked) outputs.push("sharp");
  let orient = $("orient").value;
  if (orient === "viewpoint") orient = `viewpoint:${["vx", "vy", "vz"].map((id) => Number($(id).value)).join(",")}`;
  return { model: $("model").value, outputs, orient, key: $("key").value.trim() };
}

async function runPredict() {
  const request = options();
  if (request.outputs.length === 0) {
    setStatus("error", "Ask for at least one output: normals or sharp.", "no_outputs");
    return;
  }
  const generation = state.generation;
  const sent = state.input.positions;
  $("predict").disabled = true;
  setStatus("predicting", `Predicting ${state.input.count.toLocaleString("en")} points with ${request.model}…`);
  try {
    const started = performance.now();
    const bytes = await predict(sent, request);
    const answered = performance.now();
    const cloud = parsePly(bytes);
    const decoded = performance.now();
    if (generation !== state.generation) return;
    state.answer = bytes;
    const drawn = show(cloud);
    stat("t-request", ms(answered - started));
    stat("t-decode", ms(decoded - answered));
    stat("t-draw", ms(drawn));
    stat("bytes", `${size(sent.byteLength)} / ${size(bytes.byteLength)}`);
    stat("answered-by", `${request.model}, ${request.outputs.join(" + ")}, orient ${request.orient}`);
    const sharp = cloud.sharp ? cloud.sharp.reduce((s, v) => s + v, 0) : null;
    stat("sharp-count", sharp === null ? "not asked for" : sharp.toLocaleString("en"));
    offerDownload(bytes, request.model);
    // "done" once the answer is on screen, not merely received.
    requestAnimationFrame(() => setStatus("done", `Predicted in ${ms(answered - started)}.`));
  } catch (e) {
    if (generation !== state.generation) return;
    if (e instanceof ApiError && e.kind === "unauthorized") {
      setStatus("error", "This server needs an API key: enter it above and predict again.", e.kind);
      $("key").focus();
    } else if (e instanceof ApiError) {
      setStatus("error", `The server refused: ${e.message}`, e.kind);
    } else {
      setStatus("error", `The request failed: ${e.message}`, "network");
    }
  } finally {
    $("predict").disabled = false;
  }
}

function offerDownload(bytes, model) {
  const link = $("download");
  if (link.href.startsWith("blob:")) URL.revokeObjectURL(link.href);
  link.href = URL.createObjectURL(new Blob([bytes], { type: "application/x-ply" }));
  link.download = `${state.name.replace(/ \(demo\)$/, "").replace(/\.[^.]*$/, "")}.${model}.ply`;
  link.hidden = false;
}

/** Offer the models the server lists (it needs the key where one is set); keep the defaults otherwise. */
async function listModels() {
  const served = await models($("key").value.trim());
  if (!served) return;
  const select = $("model");
  const chosen = select.value;
  select.replaceChildren(...served.map((m) => new Option(`${m.name} (${m.outputs.join(", ")})`, m.name)));
  if (served.some((m) => m.name === chosen)) select.value = chosen;
}

function wire() {
  $("file").addEventListener("change", (e) => e.target.files[0] && loadFile(e.target.files[0]));
  $("demo").addEventListener("click", () => loadDemo("fandisk"));
  $("predict").addEventListener("click", runPredict);
  $("key").addEventListener("change", listModels);
  $("orient").addEventListener("change", () => { $("viewpoint").hidden = $("orient").value !== "viewpoint"; });
  $("from-camera").addEventListener("click", () => {
    if (!state.frame) return;
    const eye = camera.eye();
    ["vx", "vy", "vz"].forEach((id, c) => { $(id).value = (state.frame.centre[c] + eye[c] * state.frame.radius).toPrecision(6); });
  });
  $("colour").addEventListener("change", () => {
    state.colour = $("colour").value;
    if (state.shown) { recolour(); redraw(); }
  });
  $("highlight").addEventListener("change", () => { if (state.shown) { recolour(); redraw(); } });
  $("glyphs").addEventListener("change", redraw);
  $("size").addEventListener("input", redraw);
  attachControls($("view"), camera, redraw);
  new ResizeObserver(redraw).observe($("view"));

  // The whole window takes a dropped file.
  window.addEventListener("dragover", (e) => { e.preventDefault(); document.body.classList.add("dragging"); });
  window.addEventListener("dragleave", (e) => { if (!e.relatedTarget) document.body.classList.remove("dragging"); });
  window.addEventListener("drop", (e) => {
    e.preventDefault();
    document.body.classList.remove("dragging");
    const file = e.dataTransfer.files[0];
    if (file) loadFile(file);
  });
}

function presetControls() {
  for (const [param, id] of [["model", "model"], ["orient", "orient"]]) {
    const value = params.get(param);
    if (value === null) continue;
    const select = $(id);
    if (![...select.options].some((o) => o.value === value)) select.add(new Option(value));
    select.value = value;
  }
  $("glyphs").checked = params.get("glyphs") === "1";
}

async function start() {
  try {
    renderer = new Renderer($("view"));
  } catch (e) {
    setStatus("error", `Cannot draw: ${e.message}`, "no_webgl");
    return;
  }
  $("view").addEventListener("webglcontextlost", (e) => {
    e.preventDefault();
    setStatus("error", "The graphics context was lost: reload the page.", "webgl_lost");
  });
  presetControls();
  wire();
  draw();
  await listModels();
  const demo = params.get("demo");
  if (demo) await loadDemo(demo);
  else setStatus("idle", "Drop a PLY or XYZ file, pick one, or load the demo.");
}

start();
