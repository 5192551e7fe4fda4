// The viewer page: load a cloud (a dropped or picked file, or a bundled demo), send it to /v1/predict,
// and show the answer. PLY and XYZ files are read here and drawn at once; scanner files (E57, LAS/LAZ, PCD)
// are not parsed in the page at all: the server reads them (poses, scales, compression) and its PLY answer
// is what is drawn. `<body data-status>` says where it stands — starting (until the controls are wired),
// idle, loading, loaded, predicting, done or error (with `data-error` the server's error kind) — for
// people and for the headless browser test.
//
// URL parameters: `demo=fandisk` loads the demo and predicts at once; `model`, `orient`, `colour` and
// `glyphs=1` preset the controls.

import { ApiError, models, predict, predictFile, scannerFormat } from "./api.js";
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
  input: null, // the cloud as loaded (null for a scanner file, until the server has read it)
  file: null, // a scanner file: { bytes, format } from api.js's scannerFormat, sent as it is
  answered: null, // the options of the answer shown, to ask for the same answer as a file
  shown: null, // what is drawn: the input, or the server's answer for it
  frame: null, // centre and radius that map the cloud into the unit ball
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

/** Nothing drawn: a scanner file is on its way to the server, which alone reads it. */
function showNothing() {
  const t = performance.now();
  state.shown = null;
  renderer.setCloud(new Float32Array(0), null);
  renderer.setColours(new Float32Array(0), new Float32Array(0));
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
  const format = scannerFormat(name);
  let cloud = null;
  if (!format) {
    try {
      cloud = parseCloud(bytes);
    } catch (e) {
      setStatus("error", `Cannot read ${name}: ${e.message}`, "unreadable_file");
      return false;
    }
  }
  state.generation++;
  state.name = name;
  state.input = cloud;
  state.file = format ? { bytes, format } : null;
  state.answered = null;
  // A scanner file's frame comes with the server's first answer.
  state.frame = cloud ? fit(cloud) : null;
  camera.reset();
  const drawn = cloud ? show(cloud) : showNothing();
  stat("name", name);
  setCount(cloud ? cloud.count : null);
  for (const id of ["sharp-count", "answered-by", "t-request", "t-decode", "bytes"]) stat(id, "–");
  stat("t-read", ms(performance.now() - readStarted));
  stat("t-draw", ms(drawn));
  hideDownload();
  $("predict").disabled = false;
  if (cloud) {
    setStatus("loaded", `${name}: ${cloud.count.toLocaleString("en")} points. Choose the options and predict.`);
  } else {
    setStatus("loaded", `${name}: a ${size(bytes.byteLength)} ${format.label} file, which the server reads: `
      + "choose the options and predict to see it.");
  }
  return true;
}

/** The point count, or "–" while a scanner file is unread. */
function setCount(count) {
  stat("points", count === null ? "–" : count.toLocaleString("en"));
  $("points").dataset.count = count ?? 0;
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
  const file = state.file;
  // The server takes f32; a cloud read in double (XYZ text, a PLY of doubles) is narrowed for the request.
  const positions = state.input?.positions;
  const sent = file ? file.bytes : positions instanceof Float32Array ? positions : Float32Array.from(positions);
  $("predict").disabled = true;
  const what = file ? state.name : `${state.input.count.toLocaleString("en")} points`;
  setStatus("predicting", `Predicting ${what} with ${request.model}…`);
  try {
    const started = performance.now();
    const bytes = file ? await predictFile(sent, file.format, request) : await predict(sent, request);
    const answered = performance.now();
    const cloud = parsePly(bytes);
    const decoded = performance.now();
    if (generation !== state.generation) return;
    state.answered = request;
    if (!state.frame) {
      // The first sight of a scanner file's points: frame them as a loaded cloud is framed.
      state.frame = fit(cloud);
      camera.reset();
    }
    setCount(cloud.count);
    const drawn = show(cloud);
    stat("t-request", ms(answered - started));
    stat("t-decode", ms(decoded - answered));
    stat("t-draw", ms(drawn));
    stat("bytes", `${size(sent.byteLength)} / ${size(bytes.byteLength)}`);
    stat("answered-by", `${request.model}, ${request.outputs.join(" + ")}, orient ${request.orient}`);
    const sharp = cloud.sharp ? cloud.sharp.reduce((s, v) => s + v, 0) : null;
    stat("sharp-count", sharp === null ? "not asked for" : sharp.toLocaleString("en"));
    if (file) offerFileDownload(file, request.model);
    else offerDownload(bytes, request.model);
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

/** `name.model.extension`, from the loaded file's name. */
function downloadName(model, extension) {
  return `${state.name.replace(/ \(demo\)$/, "").replace(/\.[^.]*$/, "")}.${model}.${extension}`;
}

function hideDownload() {
  const link = $("download");
  if (link.href.startsWith("blob:")) URL.revokeObjectURL(link.href);
  link.removeAttribute("href");
  link.hidden = true;
}

function offerDownload(bytes, model) {
  hideDownload();
  const link = $("download");
  link.href = URL.createObjectURL(new Blob([bytes], { type: "application/x-ply" }));
  link.download = downloadName(model, "ply");
  link.textContent = "Download the predicted PLY";
  link.title = "The cloud with its predicted normals and sharp labels, as binary PLY";
  link.hidden = false;
}

/**
 * The download for a scanner file: its own format, everything it held kept and the predictions added. The
 * page has only the PLY it drew, so the first click asks the server again, with the options of the answer
 * shown and that format in Accept (a second prediction, which is why it is not fetched until wanted); the
 * file is then kept for later clicks.
 */
function offerFileDownload(file, model) {
  hideDownload();
  const link = $("download");
  // A link to nowhere until clicked (an anchor without href would leave the keyboard's tab order).
  link.href = "#";
  link.download = downloadName(model, file.format.extension);
  link.textContent = `Download the predicted ${file.format.label}`;
  link.title = `Asks the server for the answer as ${file.format.label}: the input file with everything in it `
    + "kept and the predictions added (it predicts again)";
  link.hidden = false;
}

async function fetchFileDownload(event) {
  const link = $("download");
  // A PLY answer, or a scanner file already fetched: the link's blob is the file.
  if (!state.file || link.href.startsWith("blob:")) return;
  event.preventDefault();
  if (link.dataset.busy) return;
  const generation = state.generation;
  const { file, answered } = state;
  const label = link.textContent;
  link.dataset.busy = "1";
  link.textContent = `Preparing the ${file.format.label}…`;
  try {
    const bytes = await predictFile(file.bytes, file.format, answered, file.format.type);
    if (generation !== state.generation || state.answered !== answered) return;
    link.href = URL.createObjectURL(new Blob([bytes], { type: file.format.type }));
    link.click(); // now a blob link: the browser saves it
  } catch (e) {
    if (generation !== state.generation) return;
    const kind = e instanceof ApiError ? e.kind : "network";
    setStatus("error", `The ${file.format.label} download failed: ${e.message}`, kind);
  } finally {
    delete link.dataset.busy;
    // Unless another file was loaded meanwhile, whose own label stands.
    if (generation === state.generation) link.textContent = label;
  }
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
  $("download").addEventListener("click", fetchFileDownload);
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
  else setStatus("idle", "Drop a PLY, XYZ, E57, LAS, LAZ or PCD file, pick one, or load the demo.");
}

start();
