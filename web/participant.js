// Participant page: camera -> JPEG frames (ONE in flight) over the session WebSocket;
// renders the state stream; runs calibration, episodes and the per-phase survey.
// Message protocol: server/live/protocol.py (version 1).
"use strict";

const PROTOCOL_VERSION = 1;
const MAX_FPS = 15;            // frames per second at most (the server acts at its own rate)
const FRAME_W = 640, FRAME_H = 480, JPEG_QUALITY = 0.8;

const $ = (id) => document.getElementById(id);
const secret = decodeURIComponent(location.pathname.split("/").filter(Boolean).pop() || "");
const view = new SceneView($("scene"));
view.draw();

const state = {
  ws: null, stream: null, inFlight: false, lastSent: 0, seq: 0, acks: 0, okFrames: 0,
  progress: null, welcome: null, episodeRunning: false, calibrating: false, retryMs: 500,
  nextTimer: null, rtt: [],
};

// ---------------------------------------------------------------- camera
async function startCamera() {
  const msg = $("camMsg");
  if (!window.isSecureContext) {
    msg.textContent = "The camera needs a secure page: open this link as https:// or on localhost.";
    return;
  }
  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    msg.textContent = "This browser cannot use a camera. Please use a recent Chrome, Edge or Firefox.";
    return;
  }
  try {
    state.stream = await navigator.mediaDevices.getUserMedia({
      video: { width: { ideal: FRAME_W }, height: { ideal: FRAME_H }, facingMode: "user" }, audio: false,
    });
  } catch (err) {
    const why = {
      NotAllowedError: "Camera access was refused. Allow the camera for this page (the camera icon in the address bar), then reload.",
      SecurityError: "Camera access was refused by the browser's security settings.",
      NotFoundError: "No camera was found. Connect a webcam, then reload the page.",
      OverconstrainedError: "The camera cannot deliver the needed picture size.",
      NotReadableError: "The camera is in use by another program. Close it, then reload.",
    }[err.name] || `The camera could not be started (${err.name}: ${err.message}).`;
    msg.textContent = why;
    setBanner("bad", "The study needs your camera. " + why);
    return;
  }
  const video = $("video");
  video.srcObject = state.stream;
  await video.play().catch(() => {});
  msg.classList.add("hidden");
  captureLoop();
}

const grab = document.createElement("canvas");
grab.width = FRAME_W; grab.height = FRAME_H;
const grabCtx = grab.getContext("2d");

// A timer, not requestAnimationFrame: rAF stops in a hidden tab, and the server must see a
// stalled stream as "waiting for camera frames" rather than the page silently freezing.
function captureLoop() {
  const video = $("video");
  const tick = () => {
    setTimeout(tick, 10);
    const now = performance.now();
    if (state.inFlight || !state.ws || state.ws.readyState !== WebSocket.OPEN) return;
    if (now - state.lastSent < 1000 / MAX_FPS || video.readyState < 2) return;
    state.inFlight = true;   // ONE frame in flight: the next goes after this one's frame_ack
    state.lastSent = now;
    grabCtx.drawImage(video, 0, 0, FRAME_W, FRAME_H);
    grab.toBlob((blob) => {
      if (!blob || !state.ws || state.ws.readyState !== WebSocket.OPEN) { state.inFlight = false; return; }
      blob.arrayBuffer().then((buf) => state.ws.send(buf));
    }, "image/jpeg", JPEG_QUALITY);
  };
  tick();
}

// ---------------------------------------------------------------- socket
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws/participant/${encodeURIComponent(secret)}`);
  ws.binaryType = "arraybuffer";
  state.ws = ws;
  ws.onopen = () => {
    setConn("ok", "connected");
    state.retryMs = 500;
    state.inFlight = false;
    send({ type: "hello", client: navigator.userAgent.slice(0, 80) });
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    handle(msg);
  };
  ws.onclose = (ev) => {
    state.inFlight = false;
    if (ev.code === 4404) { setConn("bad", "invalid link"); setBanner("bad", "This participant link is not valid. Ask the experimenter for a new one."); return; }
    if (ev.code === 4000) { setConn("warn", "opened elsewhere"); setBanner("bad", "This session was opened in another window."); return; }
    setConn("warn", "reconnecting…");
    setTimeout(connect, state.retryMs);   // the server resumes at the right place
    state.retryMs = Math.min(state.retryMs * 2, 8000);
  };
}

function send(obj) {
  if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify({ v: PROTOCOL_VERSION, ...obj }));
}

function handle(msg) {
  switch (msg.type) {
    case "welcome":
      state.welcome = msg;
      $("who").textContent = `participant ${msg.participant} · ${msg.protocol.title || msg.protocol.name}`;
      break;
    case "progress": onProgress(msg); break;
    case "frame_ack": onAck(msg); break;
    case "calibration_target": showTarget(msg); break;
    case "calibration_progress": $("calibCount").textContent = `${msg.collected} / ${msg.needed}`; break;
    case "calibration_done":
      state.calibrating = false;
      $("calib").classList.add("hidden");
      setBanner("ok", `Calibration done (${msg.n_samples} samples).`);
      break;
    case "episode_start":
      state.episodeRunning = true;
      $("btnStart").disabled = true;
      $("btnCalibrate").disabled = true;
      view.setScene(msg.scene);
      setBanner("info", `Episode ${msg.episode + 1} of ${msg.of}: bring the blue dot to the star.`);
      break;
    case "state": view.moveAgent(msg.agent); break;
    case "paused": setBanner("bad", msg.reason); break;
    case "resumed": setBanner("info", "Tracking again. Bring the blue dot to the star."); break;
    case "episode_end": onEpisodeEnd(msg); break;
    case "policy":
      if (!msg.ok) console.warn("policy update failed", msg.error);
      break;
    case "loading": setBanner("info", `Loading the ${msg.what}…`); break;
    case "survey_saved": $("survey").close(); setBanner("ok", "Thank you! Answers saved."); break;
    case "error":
      if ($("survey").open && msg.code === "bad_fields") $("surveyError").textContent = msg.message;
      else if (msg.code !== "wrong_stage" || !state.autoStarted) setBanner("bad", msg.message);
      console.warn("server error", msg);
      break;
    case "pong": state.rtt.push(performance.now() - msg.t); break;
  }
}

function onAck(msg) {
  state.inFlight = false;   // the next frame may go now
  state.acks++;
  const found = msg.status === "ok";
  if (found) state.okFrames++;
  $("guide").classList.toggle("found", found);
  $("faceHint").textContent = found ? "Face found. Keep your head still; move only your eyes."
    : msg.status === "no_face" ? "No face found: centre your face inside the oval, with light on it." : `Frame problem: ${msg.reason}`;
  $("camStats").textContent = `frames ${state.acks} · server ${msg.ms.toFixed(1)} ms`;
}

function onProgress(p) {
  state.progress = p;
  const total = p.episodes || 0, done = p.episodes_done || 0;
  $("phaseTitle").textContent = p.block !== undefined
    ? `${p.phase_title}${p.sessions > 1 ? ` · session ${p.session_index + 1} of ${p.sessions}` : ""} · block ${p.block + 1} of ${p.blocks}`
    : "All done";
  $("bar").style.width = total ? `${(100 * done) / total}%` : "100%";
  $("progressText").textContent = total ? `${done} of ${total} episodes` : "";
  $("successText").textContent = total && done ? `goal reached in ${p.successes} of ${done}` : "";
  $("instructions").textContent = p.instructions || "";
  $("instructions").classList.toggle("hidden", !p.instructions);
  $("btnCalibrate").disabled = !["calibrate", "ready"].includes(p.stage);
  $("btnStart").disabled = p.stage !== "ready";
  const keyMode = p.reward_mode === "key";
  $("rewardHint").classList.toggle("hidden", !keyMode);
  if (keyMode) $("rewardHint").textContent = `Press ${p.reward_key === " " ? "the space bar" : p.reward_key} when the dot has reached your goal.`;
  if (p.stage === "calibrate") setBanner("info", "First, a short calibration: press Calibrate, then look at each yellow dot.");
  if (p.stage === "survey") openSurvey(p.survey);
  if (p.stage === "done") { setBanner("ok", "The study is complete. Thank you for taking part!"); view.scene = null; view.draw(); }
  if (p.stage === "ready" && !state.episodeRunning && !state.calibrating && state.autoNextPending) {
    state.autoNextPending = false;
    clearTimeout(state.nextTimer);
    state.nextTimer = setTimeout(() => { if ($("autoNext").checked && state.progress.stage === "ready") { state.autoStarted = true; send({ type: "start" }); } },
      1000 * ((state.welcome && state.welcome.inter_episode_s) || 1.5));
  }
}

function onEpisodeEnd(msg) {
  state.episodeRunning = false;
  if (msg.status === "complete") {
    view.flash = msg.success ? "ok" : "bad";
    view.draw();
    setBanner(msg.success ? "ok" : "bad", msg.success ? `Goal reached in ${msg.steps} steps!` : "Time is up for this episode.");
    state.autoNextPending = true;  // the progress message that follows decides
  } else {
    setBanner("bad", "The episode was interrupted; it will be run again.");
  }
}

// ---------------------------------------------------------------- calibration
function showTarget(t) {
  state.calibrating = true;
  const box = $("calib");
  box.classList.remove("hidden");
  const margin = 0.06;
  const x = 0.5 + t.position[0] * (0.5 - margin), y = 0.5 - t.position[1] * (0.5 - margin);
  const dot = $("calibTarget");
  dot.style.left = `${x * 100}%`;
  dot.style.top = `${y * 100}%`;
  $("calibCount").textContent = `0 / ${t.frames}`;
  $("calibWhich").textContent = `target ${t.index + 1} of ${t.of} (${t.direction})`;
}

// ---------------------------------------------------------------- survey
function openSurvey(s) {
  const dlg = $("survey");
  if (dlg.open) return;
  $("surveyTitle").textContent = `About ${state.progress.phase_title || "this phase"}`;
  const table = $("likertTable");
  table.innerHTML = "";
  const head = table.insertRow();
  head.insertCell().outerHTML = "<th></th>";
  for (let v = 1; v <= s.scale; v++) head.insertCell().outerHTML = `<th>${v}${v === 1 ? "<br>strongly disagree" : v === s.scale ? "<br>strongly agree" : ""}</th>`;
  s.likert.forEach((item, i) => {
    const row = table.insertRow();
    const c = row.insertCell();
    c.className = "item";
    c.textContent = item;
    for (let v = 1; v <= s.scale; v++) row.insertCell().innerHTML = `<input type="radio" name="q${i}" value="${v}" aria-label="${v}">`;
  });
  const free = $("freeText");
  free.innerHTML = "";
  s.text.forEach((q, i) => {
    const label = document.createElement("label");
    label.innerHTML = `<p><b></b></p><textarea name="t${i}"></textarea>`;
    label.querySelector("b").textContent = q;
    free.appendChild(label);
  });
  $("surveyForm").onsubmit = (ev) => {
    ev.preventDefault();
    const form = new FormData(ev.target);
    const likert = s.likert.map((_, i) => Number(form.get(`q${i}`)));
    if (likert.some((v) => !v)) { $("surveyError").textContent = "Please answer every statement."; return; }
    send({ type: "survey", phase: s.phase, likert, text: s.text.map((_, i) => String(form.get(`t${i}`) || "")) });
  };
  dlg.showModal();
}

// ---------------------------------------------------------------- ui
function setBanner(kind, text) { const b = $("banner"); b.className = `banner ${kind}`; b.textContent = text; }
function setConn(kind, text) { const c = $("conn"); c.className = `pill ${kind}`; c.textContent = text; }

$("btnCalibrate").onclick = () => send({ type: "calibrate" });
$("btnStart").onclick = () => { state.autoStarted = false; send({ type: "start" }); };
document.addEventListener("keydown", (ev) => {
  const p = state.progress;
  if (!p || $("survey").open) return;
  if (p.reward_mode === "key" && state.episodeRunning && ev.key === p.reward_key) { ev.preventDefault(); send({ type: "reward" }); }
  else if (ev.key === "Enter" && p.stage === "ready") send({ type: "start" });
});
setInterval(() => send({ type: "ping", t: performance.now() }), 5000);

if (!secret) setBanner("bad", "This page needs a participant link from the experimenter.");
else { connect(); startCamera(); }
