// vismpc serve: the page. Talks only to /api (see vismpc/serve/app.py); no libraries.
"use strict";
const $ = (id) => document.getElementById(id);
const SCALE = 5;  // camera pixels -> screen pixels
const state = { goalSet: [], catalogue: null, scene: null, designated: [], goals: [], goalImage: null, goalImageId: null,
                run: null, source: null, distances: [], costs: [], lastImage: null, steps: 0 };

function message(text, kind = "error") {
  const m = $("message");
  m.textContent = text || "";
  m.className = text ? kind : "";
}

async function api(path, options = {}) {
  let response;
  try {
    response = await fetch(path, options);
  } catch (e) {
    throw new Error("the server does not answer: is `vismpc serve` still running?");
  }
  const body = await response.json().catch(() => ({ error: `the server answered ${response.status}` }));
  if (!response.ok || body.error) throw new Error(body.error || `the server answered ${response.status}`);
  return body;
}

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("an image from the server could not be shown"));
    img.src = url;
  });
}

function mark(ctx, r, c, colour, ring = false) {
  const x = (c + 0.5) * SCALE, y = (r + 0.5) * SCALE;
  ctx.strokeStyle = "#000"; ctx.fillStyle = colour; ctx.lineWidth = 1.5;
  ctx.beginPath(); ctx.arc(x, y, ring ? 7 : 5, 0, 2 * Math.PI);
  ring ? (ctx.strokeStyle = colour, ctx.lineWidth = 3, ctx.stroke()) : (ctx.fill(), ctx.stroke());
}

function drawScene() {
  const canvas = $("scene-canvas"), ctx = canvas.getContext("2d");
  if (!state.lastImage) return;
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(state.lastImage, 0, 0, canvas.width, canvas.height);
  state.designated.forEach(([r, c]) => mark(ctx, r, c, "#fff"));
  if (!state.goalImageId) state.goals.forEach(([r, c]) => mark(ctx, r, c, "#00dc00", true));
  if (state.goalImage) {
    const g = $("goal-canvas"), gctx = g.getContext("2d");
    gctx.imageSmoothingEnabled = false;
    gctx.drawImage(state.goalImage, 0, 0, g.width, g.height);
    if (state.goalImageId) state.goals.forEach(([r, c]) => mark(gctx, r, c, "#00dc00", true));
  }
}

function methodModels() {
  const method = $("method").value;
  return state.catalogue.models.filter((m) => m.kind === (method === "keypoints" ? "keypoints" : "video"));
}

function fillSelect(select, names) {
  select.innerHTML = "";
  names.forEach((n) => { const o = document.createElement("option"); o.value = o.textContent = n; select.appendChild(o); });
}

async function loadScene() {
  const method = $("method").value, seed = $("seed").value;
  message("loading the scene", "info");
  try {
    const scene = await api(`/api/scene?method=${encodeURIComponent(method)}&seed=${encodeURIComponent(seed)}`);
    state.scene = scene; state.designated = []; state.goals = [];
    for (const c of [$("scene-canvas"), $("goal-canvas")]) { c.width = scene.width * SCALE; c.height = scene.height * SCALE; }
    state.lastImage = await loadImage(scene.image);
    state.goalImage = scene.goal_image ? await loadImage(scene.goal_image) : null;
    if (method === "video") { state.goalImageId = null; $("goal-upload").value = ""; }
    $("goal-panel").hidden = !state.goalImage;
    $("camera-name").textContent = `(${scene.camera}, ${scene.height}x${scene.width})`;
    drawScene();
    message("");
  } catch (e) { message(e.message); }
}

const HINTS = {
  video: ["Click the object pixel to move (white), then where it should go (green). Up to four pairs.",
          "The real image with the designated (white) and goal (green) pixels | the predicted image at the end of " +
          "the chosen plan | each designated pixel's predicted distribution."],
  goals: ["Goal images: the robot plans towards whatever its goal scorer sees as success; nothing to click.",
          "The camera image | the predicted image at the end of the chosen plan (what the scorer judges). " +
          "The plot's blue line is the scorer's success probability on the real image."],
  keypoints: ["Keypoints: the goal is the goal image below (change the seed for another task); nothing to click.",
              "The camera image with the current (blue) and goal (red) keypoints and the planned pusher path (yellow)."],
};

function onMethod() {
  const method = $("method").value;
  $("pixel-options").hidden = method !== "video"; $("goals-options").hidden = method !== "goals";
  $("cem-options").hidden = method === "keypoints"; $("keypoint-options").hidden = method !== "keypoints";
  [$("click-hint").textContent, $("prediction-hint").textContent] = HINTS[method];
  fillSelect($("model"), methodModels().map((m) => m.name));
  const preferred = state.catalogue.defaults.models[$("method").value];
  if (preferred) $("model").value = preferred;
  loadScene();
}

function pixelAt(event, canvas) {  // the (row, col) of the camera pixel under the cursor (pixel centres at integers)
  const rect = canvas.getBoundingClientRect();
  const x = event.clientX - rect.left, y = event.clientY - rect.top;
  if (x < 0 || y < 0 || x >= rect.width || y >= rect.height) return null;
  const rows = canvas.height / SCALE, cols = canvas.width / SCALE;
  return [Math.min(rows - 1, Math.floor(y / rect.height * rows)), Math.min(cols - 1, Math.floor(x / rect.width * cols))];
}

function onStageClick(event, isGoalImage) {
  if (!state.scene) return;
  if ($("method").value !== "video") { message(HINTS[$("method").value][0], "info"); return; }
  const p = pixelAt(event, isGoalImage ? $("goal-canvas") : $("scene-canvas"));
  if (!p) { message("click inside the image"); return; }
  const wantsGoal = state.designated.length > state.goals.length;
  if (state.goalImageId && wantsGoal !== isGoalImage) {
    message(wantsGoal ? "now click the goal in the goal image" : "click the designated pixel in the camera image first");
    return;
  }
  if (!wantsGoal && state.designated.length >= 4) { message("at most four designated pixels: clear the clicks"); return; }
  (wantsGoal ? state.goals : state.designated).push(p);
  message(wantsGoal ? `goal ${p[0]},${p[1]}` : `designated pixel ${p[0]},${p[1]}: now click its goal`, "info");
  drawScene();
}

async function onGoalSet() {
  state.goalSet = []; $("goal-thumbs").innerHTML = "";
  const files = Array.from($("goal-set-upload").files);
  if (files.length < 2 || files.length > 10) { message("choose 2 to 10 goal images"); return; }
  try {
    for (const file of files) {
      const body = await api("/api/goal-image", { method: "POST", body: file,
                                                  headers: { "Content-Type": file.type || "application/octet-stream" } });
      state.goalSet.push(body.id);
      const img = document.createElement("img"); img.src = body.image; $("goal-thumbs").appendChild(img);
    }
    message(`${files.length} goal images loaded`, "info");
  } catch (e) { state.goalSet = []; $("goal-thumbs").innerHTML = ""; message(e.message); }
}

async function onUpload() {
  const file = $("goal-upload").files[0];
  if (!file) return;
  try {
    const body = await api("/api/goal-image", { method: "POST", body: file,
                                                headers: { "Content-Type": file.type || "application/octet-stream" } });
    state.goalImageId = body.id; state.goalImage = await loadImage(body.image); state.goals = [];
    $("goal-panel").hidden = false;
    message("goal image loaded: click each goal in it", "info");
    drawScene();
  } catch (e) {
    $("goal-upload").value = "";
    message(e.message);
  }
}

function drawPlot() {  // each series scaled to its own range; the distance axis is labelled (top, bottom)
  const canvas = $("plot"), ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height, pad = 40;
  ctx.clearRect(0, 0, W, H);
  ctx.strokeStyle = "#999"; ctx.lineWidth = 1; ctx.strokeRect(pad, 6, W - pad - 6, H - 30);
  const maxStep = Math.max(1, ...state.distances.map((d) => d[0]), ...state.costs.map((d) => d[0]));
  const line = (points, colour) => {
    if (!points.length) return null;
    const vals = points.map((p) => p[1]);
    let lo = Math.min(...vals), hi = Math.max(...vals);
    const margin = Math.max((hi - lo) * 0.1, Math.abs(hi) * 0.02, 1e-3);
    lo -= margin; hi += margin;
    ctx.strokeStyle = colour; ctx.lineWidth = 2; ctx.beginPath();
    points.forEach(([s, v], i) => {
      const x = pad + (W - pad - 6) * s / maxStep, y = 6 + (H - 30) * (1 - (v - lo) / (hi - lo));
      i ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
    });
    ctx.stroke();
    return [lo, hi];
  };
  const range = line(state.distances, "#2a6fdb");
  line(state.costs, "#e07b00");
  ctx.fillStyle = "#333"; ctx.font = "11px sans-serif";
  ctx.fillText("step 0", pad, H - 10);
  ctx.fillText(`step ${maxStep}`, W - 50, H - 10);
  if (range) {
    ctx.fillStyle = "#2a6fdb";
    ctx.fillText(`${range[1].toFixed(1)}`, 2, 16);
    ctx.fillText(`${range[0].toFixed(1)}`, 2, H - 26);
    ctx.fillText(state.unit || "", 2, H / 2);
  }
}

function setRunning(running) {
  $("run").disabled = running; $("stop").disabled = !running; $("load").disabled = running;
}

async function onRun() {
  const method = $("method").value;
  const body = { method, model: $("model").value, seed: Number($("seed").value), record: $("record").checked };
  if (method === "video") {
    if (!state.designated.length || state.designated.length !== state.goals.length) {
      message("click a designated pixel and its goal first"); return;
    }
    Object.assign(body, { designated: state.designated, goals: state.goals, tracker: $("tracker").value,
                          registration: $("registration").value, goal_image: state.goalImageId,
                          population: Number($("population").value), iterations: Number($("iterations").value),
                          plans: Number($("plans").value) });
  } else if (method === "goals") {
    if (state.goalSet.length < 2) { message("upload 2 to 10 goal images first"); return; }
    Object.assign(body, { goal_images: state.goalSet, scorer: $("scorer").value, classifier: $("classifier").value,
                          population: Number($("population").value), iterations: Number($("iterations").value),
                          plans: Number($("plans").value) });
  } else {
    body.steps = Number($("steps").value);
  }
  state.distances = []; state.costs = []; state.steps = 0;
  state.unit = { video: "px", goals: "p", keypoints: "cm" }[method];
  $("step-count").textContent = "0"; $("distance").textContent = "-"; $("final-distance").textContent = "-";
  $("downloads").innerHTML = ""; $("prediction").removeAttribute("src");
  try {
    const { run } = await api("/api/run", { method: "POST", headers: { "Content-Type": "application/json" },
                                           body: JSON.stringify(body) });
    state.run = run; setRunning(true); message("started", "info");
    listen(run);
  } catch (e) { message(e.message); }
}

function listen(run) {
  const source = new EventSource(`/api/runs/${run}/events`);
  state.source = source;
  let chain = Promise.resolve();  // events are handled one after another, in order (images load asynchronously)
  source.onmessage = (msg) => { chain = chain.then(() => handle(JSON.parse(msg.data), run, source)); };
  source.onerror = () => {
    if (source.readyState === EventSource.CLOSED) return;
    source.close(); setRunning(false); message("the connection to the server was lost");
  };
}

async function handle(e, run, source) {
  if (e.type === "progress") message(e.message, e.message.startsWith("warning") ? "error" : "info");
  if (e.type === "reset" || e.type === "step") {
    state.lastImage = await loadImage(e.image);
    drawScene();
    if (e.distance !== null && e.distance !== undefined) {
      state.distances.push([e.step || 0, e.distance]);
      $("distance").textContent = `${e.distance.toFixed(2)} ${state.unit}`;
    }
    if (e.type === "step") { state.steps = e.step; $("step-count").textContent = String(e.step); }
    drawPlot();
  }
  if (e.type === "plan") {
    if (e.frame) $("prediction").src = e.frame;
    state.costs.push([e.step, e.cost]);
    message(`planned at step ${e.step}: cost ${e.cost.toFixed(3)}`, "info");
    drawPlot();
  }
  if (e.type === "end" || e.type === "error") {
    source.close(); setRunning(false);
    if (e.type === "error") { message(e.message); return; }
    const last = state.distances[state.distances.length - 1];
    $("final-distance").textContent = last ? `${last[1].toFixed(2)} ${state.unit}` : "-";
    const s = e.summary;
    const f = (v) => (v === null || v === undefined ? "-" : v.toFixed(2));
    message(`${s.stopped ? "stopped" : "done"}: ${s.steps} steps, ${f(s.start_distance)} -> ` +
            `${f(s.final_distance)} ${s.unit}`, "info");
    const links = ["episode.gif", "episode.json"].concat(s.recorded ? ["episode.rrd"] : []);
    $("downloads").innerHTML = links.map((n) => `<a href="/api/runs/${run}/${n}" download="${n}">${n}</a>`).join("");
  }
}

async function onStop() {
  if (!state.run) return;
  try { await api(`/api/runs/${state.run}/stop`, { method: "POST" }); message("stopping after this step", "info"); }
  catch (e) { message(e.message); }
}

async function init() {
  try {
    state.catalogue = await api("/api/catalogue");
  } catch (e) { message(e.message); return; }
  const d = state.catalogue.defaults;
  $("population").value = d.population; $("iterations").value = d.iterations; $("plans").value = d.plans;
  $("steps").value = d.steps; $("seed").value = d.seed;
  $("record").checked = state.catalogue.record; $("record").disabled = !state.catalogue.record;
  fillSelect($("tracker"), state.catalogue.trackers);
  fillSelect($("registration"), state.catalogue.models.filter((m) => m.kind === "registration").map((m) => m.name));
  fillSelect($("classifier"), state.catalogue.models.filter((m) => m.kind === "classifier").map((m) => m.name));
  $("goal-set-upload").onchange = onGoalSet;
  $("method").onchange = onMethod; $("load").onclick = loadScene;
  $("clear").onclick = () => { state.designated = []; state.goals = []; drawScene(); message(""); };
  $("stage").onclick = (e) => onStageClick(e, false);
  $("goal-stage").onclick = (e) => onStageClick(e, true);
  $("goal-upload").onchange = onUpload;
  $("run").onclick = onRun; $("stop").onclick = onStop;
  onMethod();
}

init();
