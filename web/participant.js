// Participant page: camera -> JPEG frames (ONE in flight) over the session WebSocket;
// renders the state stream; runs calibration, episodes and the per-phase survey.
// Message protocol: server/live/protocol.py (version 1).
"use strict";

const PROTOCOL_VERSION = 1;
const MAX_FPS = 15;            // frames per second at most (the server acts at its own rate)
const FRAME_W = 640, FRAME_H = 480, JPEG_QUALITY = 0.8;

const $ = (id) => document.getElementById(id);
// The link is /p/<secret>; a bare /p/ (or /p) has none.
const secret = decodeURIComponent((location.pathname.match(/^\/p\/([^/]+)/) || [])[1] || "");
const view = new SceneView($("scene"));
view.draw();

const state = {
  ws: null, stream: null, inFlight: false, lastSent: 0, seq: 0, acks: 0, okFrames: 0,
  progress: null, welcome: null, episodeRunning: false, calibrating: false, retryMs: 500,
  nextTimer: null, rtt: [],
  starting: false,        // a start was sent; no second one until the server answers
  autoNextPending: false, // the next "ready" starts an episode by itself (auto-continue)
  lastResult: "",         // the last episode's result, kept in the banner while ready
  announcedPhase: null,   // "<phase>/<session>" whose beginning was announced
  cameraProblem: "",      // why the camera does not deliver (shown instead of the stage)
  calibTimer: null, stopped: false, lastCalibration: null, autoArmed: false,
};
// Participant-facing texts for server errors: the server's own message (which may name files
// or exceptions) goes to the console for the experimenter, never onto the page.
const PLAIN_ERROR = "Something went wrong on the study server. Please wait for the experimenter.";
const WAIT_TEXT = "Please wait for the experimenter: the next part of the study is being prepared.";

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
    state.cameraProblem = "The study needs your camera. " + why;
    showStage();
    return;
  }
  if (state.stopped) { stopCamera(); return; }  // the link was refused while asking
  const video = $("video");
  video.srcObject = state.stream;
  await video.play().catch(() => {});
  msg.classList.add("hidden");
  showStage();
  captureLoop();
}

// The camera is released as soon as the study no longer needs it (done, invalid link, the
// session taken over by another tab): the browser's camera light goes off.
function stopCamera(text = "Camera off.") {
  if (state.stream) for (const t of state.stream.getTracks()) t.stop();
  state.stream = null;
  const video = $("video");
  video.pause();
  video.srcObject = null;
  $("camMsg").textContent = text;
  $("camMsg").classList.remove("hidden");
  $("faceHint").textContent = "";
  $("guide").classList.remove("found");
}

// A state in which the page has nothing more to do: the study UI is replaced by a message.
function fatal(title, text) {
  state.stopped = true;
  stopCamera();
  clearTimeout(state.nextTimer);
  hideCalibration();
  $("stage").classList.add("hidden");
  $("fatal").classList.remove("hidden");
  $("fatalTitle").textContent = title;
  $("fatalText").textContent = text;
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
    if (state.ws !== ws) return;
    if (ev.code === 4404) { setConn("bad", "invalid link"); fatal("This link is not valid", "This participant link is not valid. Ask the experimenter for a new one."); return; }
    if (ev.code === 4000) { setConn("warn", "opened elsewhere"); fatal("Opened in another window", "This session was opened in another window or tab, which goes on from here. You can close this one."); return; }
    if (state.stopped) return;
    // Whatever ran is over on the server (an interrupted episode is stored as aborted and run
    // again): drop it here too, so that nothing stale stays on screen while reconnecting.
    if (state.episodeRunning && $("autoNext").checked) state.autoNextPending = true;
    if (state.episodeRunning) state.lastResult = "The episode was interrupted; it will be run again.";
    state.episodeRunning = false;
    state.starting = false;
    state.autoArmed = false;
    clearTimeout(state.nextTimer);
    hideCalibration();
    view.scene = null; view.draw();
    $("btnStart").disabled = true;
    $("btnCalibrate").disabled = true;
    setConn("warn", "reconnecting…");
    setBanner("bad", "The connection to the study server was lost. Reconnecting…");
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
    case "calibration_progress": $("calibCount").textContent = `${msg.collected} / ${msg.needed}`; armCalibrationTimer(); break;
    case "calibration_cancelled": hideCalibration(); break;
    case "calibration_done": {
      hideCalibration();
      state.lastCalibration = msg;
      const acc = msg.validation_accuracy !== undefined ? `, accuracy ${Math.round(100 * msg.validation_accuracy)}%` : "";
      if (msg.accepted === false) setBanner("bad", `The calibration was not accurate enough (${Math.round(100 * msg.validation_accuracy)}%, needs ${Math.round(100 * msg.min_accuracy)}%). Keep your head still, look at each dot, and press Calibrate again.`);
      else { state.lastResult = `Calibration done (${msg.n_samples} samples${acc}).`; setBanner("ok", state.lastResult); }
      break;
    }
    case "episode_start":
      state.episodeRunning = true;
      state.starting = false;
      state.autoNextPending = false;
      $("btnStart").disabled = true;
      $("btnCalibrate").disabled = true;
      view.flash = null;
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
    case "loading": setBanner("info", `Loading the ${msg.what}… (a few seconds)`); break;
    case "survey_saved": $("survey").close(); state.lastResult = "Thank you! Answers saved."; setBanner("ok", state.lastResult); break;
    case "error": onError(msg); break;
    case "pong": state.rtt.push(performance.now() - msg.t); break;
  }
}

function onError(msg) {
  console.warn("server error", msg);   // the detail, for the experimenter's eyes
  state.starting = false;
  if ($("survey").open && msg.code === "bad_fields") { $("surveyError").textContent = msg.message; return; }
  if (["wrong_stage", "busy", "needs_calibration", "policy_unavailable"].includes(msg.code)) {
    // Our idea of the stage was stale, or the server is not ready for it: ask where we are;
    // the progress answer puts the right state on screen.
    send({ type: "hello" });
    return;
  }
  if (msg.code === "replaced" || msg.code === "unknown_link") return;  // the close follows
  setBanner("bad", PLAIN_ERROR);
  send({ type: "hello" });
}

function onAck(msg) {
  state.inFlight = false;   // the next frame may go now
  if (!state.stream) return;  // the camera was stopped: a late ack changes nothing on screen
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
  const keyMode = p.reward_mode === "key";
  $("rewardHint").classList.toggle("hidden", !keyMode);
  if (keyMode) $("rewardHint").textContent = `Press ${p.reward_key === " " ? "the space bar" : p.reward_key} when the dot has reached your goal.`;
  if (p.stage !== "episode") state.episodeRunning = false;
  if (p.stage !== "calibrating" && state.calibrating) hideCalibration();
  if (p.stage === "survey") openSurvey(p.survey);
  showStage();
}

// The banner and the buttons always say what the server's latest progress says (after a
// reconnect or a reload too), plus what the page itself knows (camera, last result).
function showStage() {
  const p = state.progress;
  const camOk = !!state.stream;
  const ready = p && p.stage === "ready" && !p.blocked && !state.starting && !state.episodeRunning;
  $("btnCalibrate").disabled = !p || !camOk || !["calibrate", "ready"].includes(p.stage) || state.starting;
  $("btnStart").disabled = !ready || !camOk;
  if (!p || state.stopped) return;
  if (p.stage === "done") {
    clearTimeout(state.nextTimer);
    setBanner("ok", "The study is complete. Thank you for taking part!");
    view.scene = null; view.draw();
    stopCamera("The study is complete: the camera is off.");
    return;
  }
  if (state.cameraProblem) { setBanner("bad", state.cameraProblem); return; }
  if (p.stage === "calibrate") {
    const c = state.lastCalibration;
    if (!(c && c.accepted === false)) setBanner("info", "First, a short calibration: press Calibrate, then look at each yellow dot.");
    return;
  }
  if (p.stage === "survey") { setBanner("info", "Please answer the questions about this phase."); return; }
  if (p.stage !== "ready" || state.episodeRunning || state.starting) return;
  if (p.blocked) {
    clearTimeout(state.nextTimer);
    state.autoArmed = false;
    setBanner("info", WAIT_TEXT);
    return;
  }
  const phaseKey = `${p.phase}/${p.session_index}`;
  if (p.episodes_done === 0 && state.announcedPhase !== phaseKey) {
    // A new phase (or session) begins: say so and wait for the participant, even in
    // auto-continue mode (it used to start 1.5 s after the survey without a word).
    state.announcedPhase = phaseKey;
    state.autoNextPending = false;
    state.autoArmed = false;
    clearTimeout(state.nextTimer);
    setBanner("info", `${state.lastResult} ${p.phase_title}${p.sessions > 1 ? `, session ${p.session_index + 1} of ${p.sessions},` : ""} begins: read the instructions, then press Start (or Enter).`.trim());
    return;
  }
  state.announcedPhase = phaseKey;
  const next = `episode ${p.episodes_done + 1} of ${p.episodes}`;
  if (state.autoNextPending && $("autoNext").checked) {
    state.autoNextPending = false;
    state.autoArmed = true;
    setBanner(state.lastResult.startsWith("Goal") ? "ok" : "info", `${state.lastResult} The next ${next} starts in a moment…`.trim());
    clearTimeout(state.nextTimer);
    state.nextTimer = setTimeout(() => {
      state.autoArmed = false;
      const q = state.progress;
      if ($("autoNext").checked && q.stage === "ready" && !q.blocked && !state.starting && !state.episodeRunning) startEpisode();
      else showStage();
    }, 1000 * ((state.welcome && state.welcome.inter_episode_s) || 1.5));
    return;
  }
  if (state.autoArmed) return;  // "starts in a moment" stays until the timer fires
  setBanner("info", `${state.lastResult} Press Start (or Enter) for ${next}.`.trim());
}

function startEpisode() {
  if (state.starting || state.episodeRunning) return;
  state.starting = true;   // until episode_start or an error: a second press does nothing
  clearTimeout(state.nextTimer);
  state.nextTimer = null;
  state.autoArmed = false;
  showStage();
  setBanner("info", "Starting the episode…");
  send({ type: "start" });
}

function onEpisodeEnd(msg) {
  state.episodeRunning = false;
  if (msg.status === "complete") {
    view.flash = msg.success ? "ok" : "bad";
    view.draw();
    state.lastResult = msg.success ? `Goal reached in ${msg.steps} steps!` : "Time is up for this episode.";
    setBanner(msg.success ? "ok" : "bad", state.lastResult);
  } else {
    state.lastResult = "The episode was interrupted; it will be run again.";
    setBanner("bad", state.lastResult);
  }
  state.autoNextPending = $("autoNext").checked;  // the progress message that follows decides
}

// ---------------------------------------------------------------- calibration
function showTarget(t) {
  state.calibrating = true;
  const box = $("calib");
  box.classList.remove("hidden");
  const margin = 0.06;
  const x = 0.5 + t.position[0] * (0.5 - margin), y = 0.5 - t.position[1] * (0.5 - margin);
  const dot = $("calibTarget");
  dot.classList.toggle("validation", !!t.validation);
  dot.style.left = `${x * 100}%`;
  dot.style.top = `${y * 100}%`;
  $("calibCount").textContent = `0 / ${t.frames}`;
  $("calibHint").textContent = t.validation ? "Now a check: look at the blue dot until it moves." : "Look at the yellow dot and keep looking until it moves.";
  $("calibWhich").textContent = t.validation ? `check ${t.index + 1} of ${t.of} (${t.direction})` : `target ${t.index + 1} of ${t.of} (${t.direction})`;
  armCalibrationTimer((t.settle_s || 0) * 1000);
}

// No counted frame for calibration.stall_timeout_s (no camera, no face in view): give up with
// a reason instead of a full-screen dot that waits forever.
function armCalibrationTimer(extraMs = 0) {
  clearTimeout(state.calibTimer);
  const s = (state.welcome && state.welcome.calibration && state.welcome.calibration.stall_timeout_s) || 30;
  state.calibTimer = setTimeout(() => {
    if (!state.calibrating) return;
    send({ type: "cancel" });
    hideCalibration();
    state.lastCalibration = { accepted: false };
    setBanner("bad", `The calibration stopped: no face was seen for ${Math.round(s)} s. Check that your face is inside the oval and lit, then press Calibrate again.`);
  }, s * 1000 + extraMs);
}

function hideCalibration() {
  state.calibrating = false;
  clearTimeout(state.calibTimer);
  $("calib").classList.add("hidden");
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

$("btnCalibrate").onclick = () => { state.lastCalibration = null; send({ type: "calibrate" }); };
$("calibCancel").onclick = () => {
  send({ type: "cancel" });
  hideCalibration();
  state.lastCalibration = { accepted: false };
  setBanner("info", "Calibration cancelled. Press Calibrate when you are ready.");
};
$("btnStart").onclick = startEpisode;
document.addEventListener("keydown", (ev) => {
  const p = state.progress;
  if (!p || $("survey").open) return;
  if (p.reward_mode === "key" && state.episodeRunning && ev.key === p.reward_key) { ev.preventDefault(); send({ type: "reward" }); }
  else if (ev.key === "Enter" && !$("btnStart").disabled) startEpisode();
});
setInterval(() => send({ type: "ping", t: performance.now() }), 5000);
// While the experimenter prepares the next part (no ORBIT policy yet), ask every 2 s whether
// it is there: the server's answer clears the waiting state by itself.
setInterval(() => { if (state.progress && state.progress.blocked) send({ type: "hello" }); }, 2000);

if (!secret) fatal("No participant link", "This page needs a participant link from the experimenter (it looks like /p/ followed by a code).");
else { connect(); startCamera(); }
