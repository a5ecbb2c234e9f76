// Experimenter page: studies, participants and their links, pretraining, live sessions, jobs,
// export. Every /api call carries the token given at server start-up (kept in sessionStorage).
"use strict";

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem("orbitToken") || new URLSearchParams(location.hash.slice(1)).get("token") || "";
let selectedStudy = null;
let protocols = [];
let studies = [];
let studyDetail = null;
let customProtocol = null;   // the validated document of a pasted/uploaded protocol
let pollTimer = null;
let polling = false;
const rendered = {};         // table id -> JSON of what it shows (re-render only on change)

class AuthError extends Error {}

async function api(path, opts = {}) {
  const res = await fetch(path, {
    ...opts,
    headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}`, ...(opts.headers || {}) },
  });
  if (res.status === 401) { setAuth(false); throw new AuthError("the token was refused: enter the token printed when the server started"); }
  const body = res.headers.get("content-type")?.includes("json") ? await res.json() : await res.text();
  if (!res.ok) throw new Error(typeof body === "object" ? (typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)) : body);
  return body;
}

function setAuth(ok) {
  const a = $("authState"); a.className = `pill ${ok ? "ok" : "bad"}`; a.textContent = ok ? "token accepted" : "token refused";
  // A refused token stops the 1 s polling: it would only be refused again, forever.
  if (!ok) stopPolling();
}
function showError(e) { $("err").textContent = e ? String(e.message || e) : ""; }
function cell(row, text, cls) { const c = row.insertCell(); c.textContent = text ?? "–"; if (cls) c.className = cls; return c; }
const fmt = (v, d = 1) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));
const pct = (v) => (v === null || v === undefined ? "–" : `${Math.round(100 * v)}%`);

// Tables are rebuilt only when what they show changed: a rebuild every poll would replace a
// button between the experimenter's press and release.
function changed(id, data) {
  const key = JSON.stringify(data);
  if (rendered[id] === key) return false;
  rendered[id] = key;
  return true;
}

// ---------------------------------------------------------------- protocols
async function loadProtocols() {
  protocols = await api("/api/protocols");
  renderProtocolSelect();
}

function renderProtocolSelect() {
  const sel = $("protocolSelect");
  const keep = sel.value;
  sel.innerHTML = "";
  for (const p of protocols) {
    const o = document.createElement("option"); o.value = p.name; o.textContent = p.error ? `${p.name} (invalid)` : p.name; o.disabled = !!p.error; sel.appendChild(o);
  }
  if (customProtocol) {
    const o = document.createElement("option"); o.value = "__custom__"; o.textContent = `custom: ${customProtocol.name}`; sel.appendChild(o);
  }
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
  describeProtocol();
}

function summary(p) {
  return `${p.title || p.name}: ` + p.phases.map((ph) => `${ph.id} = ${ph.interface}${ph.finetune ? " (fine-tuned)" : ""}, ${ph.sessions > 1 ? ph.sessions + " x " : ""}${ph.episodes} episodes`).join("; ")
    + (p.counterbalance ? "; order counterbalanced" : "")
    + (p.calibration && p.calibration.validation && p.calibration.validation.length ? `; calibration validated${p.calibration.min_accuracy !== null ? ` (at least ${pct(p.calibration.min_accuracy)})` : ""}` : "");
}

function describeProtocol() {
  const v = $("protocolSelect").value;
  const p = v === "__custom__" ? customProtocol : protocols.find((x) => x.name === v);
  $("protocolInfo").textContent = p ? summary(p) + (p.folder ? ` · ${p.folder}` : "") : "";
}

async function checkProtocol() {
  const out = $("protocolCheck");
  out.className = "small";
  out.textContent = "checking…";
  try {
    const r = await api("/api/protocols/check", { method: "POST", body: JSON.stringify({ text: $("protocolText").value, format: $("protocolFormat").value }) });
    customProtocol = { ...r, document: r.protocol };
    out.className = "small ok-text";
    out.textContent = `Valid: ${summary(r)}. Choose “custom: ${r.name}” above and create the study.`;
    renderProtocolSelect();
    $("protocolSelect").value = "__custom__";
    describeProtocol();
  } catch (e) {
    if (e instanceof AuthError) return showError(e);
    customProtocol = null;
    renderProtocolSelect();
    out.className = "small error";
    out.textContent = String(e.message || e);   // the API's own validation message
  }
}

// ---------------------------------------------------------------- studies
async function loadStudies() {
  studies = await api("/api/studies");
  if (selectedStudy === null && studies.length) selectedStudy = studies[studies.length - 1].id;
  const body = $("studies").tBodies[0];
  if (changed("studies", [studies, selectedStudy])) {
    body.innerHTML = "";
    for (const s of studies) {
      const r = body.insertRow();
      const sel = selectedStudy === s.id;
      if (sel) r.className = "selected";
      cell(r, s.id); cell(r, s.name); cell(r, s.protocol); cell(r, s.participants); cell(r, s.complete_episodes);
      const b = document.createElement("button");
      b.type = "button";
      b.className = sel ? "" : "secondary";
      b.textContent = sel ? "selected" : "open";
      b.setAttribute("aria-pressed", String(sel));
      b.dataset.study = s.id;
      b.onclick = () => { selectedStudy = s.id; rendered.studies = null; refresh(); };
      r.insertCell().appendChild(b);
    }
  }
  renderPretrainSource();
}

function renderPretrainSource() {
  const sel = $("pretrainSource");
  const keep = sel.value;
  const policy = studyDetail && studyDetail.policy;
  const others = studies.filter((s) => s.id !== selectedStudy);
  if (changed("pretrainSource", [others.map((s) => [s.name, s.complete_episodes]), policy && policy.offline_study])) {
    sel.innerHTML = "";
    for (const s of others) {
      const o = document.createElement("option");
      o.value = s.name;
      o.textContent = `${s.name} (${s.complete_episodes} complete episodes)`;
      sel.appendChild(o);
    }
    if (!others.length) { const o = document.createElement("option"); o.value = ""; o.textContent = "(no other study yet)"; sel.appendChild(o); }
    const names = others.map((s) => s.name);
    if (names.includes(keep)) sel.value = keep;
    else if (policy && names.includes(policy.offline_study)) sel.value = policy.offline_study;
    else {  // the study with the most complete episodes is the likely offline collection
      const best = [...others].sort((a, b) => b.complete_episodes - a.complete_episodes)[0];
      if (best) sel.value = best.name;
    }
  }
  describePretraining();
}

function describePretraining() {
  const src = studies.find((s) => s.name === $("pretrainSource").value);
  const target = studies.find((s) => s.id === selectedStudy);
  const needed = studyDetail && studyDetail.policy && studyDetail.policy.needed;
  const btn = $("btnPretrain");
  btn.disabled = !src || !target || !src.complete_episodes || !needed;
  const info = $("pretrainInfo");
  if (!target) { info.textContent = "Create or open a study first."; return; }
  if (!needed) { info.textContent = `“${target.name}” has no ORBIT phase: nothing to pretrain.`; return; }
  if (!src) { info.textContent = "Pretraining needs a study with offline episodes (e.g. one on the offline_collection protocol)."; return; }
  info.textContent = src.complete_episodes
    ? `Pretrains ORBIT for “${target.name}” on the ${src.complete_episodes} complete episodes (${src.complete_steps} steps) of “${src.name}”, at the ${$("pretrainScale").value} scale${$("pretrainCenter").checked ? ", each episode's gaze centred on its calibration (participants then need a calibration before ORBIT episodes)" : ""}; fine-tuning then mixes in the same episodes.`
    : `“${src.name}” has no complete episodes yet: collect offline episodes first.`;
}

async function loadStudy() {
  const body = $("participants").tBodies[0];
  if (selectedStudy === null) {
    studyDetail = null;
    $("studyTitle").textContent = "Participants (create a study first)";
    body.innerHTML = "";
    rendered.participants = null;
    showPolicy(null);
    return;
  }
  const s = await api(`/api/studies/${selectedStudy}`);
  studyDetail = s;
  $("studyTitle").textContent = `Participants of “${s.name}” (${s.protocol.name})`;
  if (changed("participants", s.participants)) {
    body.innerHTML = "";
    for (const p of s.participants) {
      const r = body.insertRow();
      cell(r, p.code); cell(r, p.order.join(" → ")); cell(r, `${p.episodes_done} / ${p.total_episodes}`); cell(r, p.successes);
      const c = cell(r, "shown once; ", "muted small");
      linkButton(c, "new link", async () => {
        const n = await api(`/api/studies/${selectedStudy}/participants/${p.participant_id}/link`, { method: "POST" });
        showLink(`New link for ${n.code} (the old one no longer works), shown only now: `, n.link);
      });
      linkButton(c, "revoke", async () => {
        if (!confirm(`Revoke the link of ${p.code}? It stops working at once.`)) return;
        await api(`/api/studies/${selectedStudy}/participants/${p.participant_id}/revoke`, { method: "POST" });
        $("newLinkBox").classList.remove("hidden");
        $("newLink").textContent = `The link of ${p.code} is revoked (issue a new one to continue).`;
        $("btnCopyLink").classList.add("hidden");
      });
    }
    if (!s.participants.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 5; c.className = "muted"; c.textContent = "No participant registered yet."; }
  }
  showPolicy(s.policy);
}

// Re-issue / revoke a participant's link (the API keeps only a hash, so a lost link is
// replaced, never shown again).
function linkButton(td, label, action) {
  const b = document.createElement("button");
  b.type = "button"; b.className = "secondary small"; b.textContent = label;
  b.onclick = () => action().catch(showError);
  td.appendChild(b);
}

// The export is fetched with the Bearer header and saved from a blob: a token in a link
// would land in the server's access log and the browser's history.
async function downloadExport() {
  if (selectedStudy === null) throw new Error("select a study first");
  const res = await fetch(`/api/studies/${selectedStudy}/export`, { headers: { Authorization: `Bearer ${token}` } });
  if (res.status === 401) { setAuth(false); throw new Error("the token was refused"); }
  if (!res.ok) throw new Error(`export failed: ${res.status} ${await res.text()}`);
  const name = /filename="([^"]+)"/.exec(res.headers.get("content-disposition") || "")?.[1] || "export.zip";
  const url = URL.createObjectURL(await res.blob());
  const a = document.createElement("a");
  a.href = url; a.download = name; document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}
$("btnExport").onclick = () => downloadExport().catch(showError);

function showPolicy(policy) {
  const el = $("policyState");
  if (!policy || !policy.needed) { el.classList.add("hidden"); return; }
  el.classList.remove("hidden");
  if (policy.ready) {
    const pt = policy.pretraining;
    el.className = "small notice ok";
    el.textContent = pt
      ? `ORBIT policy ready: pretrained on ${pt.episodes} episodes of “${pt.source_study}” (${pt.scale} scale${pt.centered_commands ? ", gaze centred on each calibration" : ""}).`
      : "ORBIT policy ready (checkpoint given at server start).";
  } else {
    el.className = "small notice warn";
    el.textContent = `ORBIT phases cannot start yet: ${policy.problem}. Participants who reach one see “please wait for the experimenter” until then.`;
  }
}

// ---------------------------------------------------------------- live sessions, jobs
async function loadLive() {
  const rows = await api("/api/live");
  const names = Object.fromEntries(studies.map((s) => [s.id, s.name]));
  const body = $("live").tBodies[0];
  // All live participants, of every study (not only the selected one), the selected study's first.
  rows.sort((a, b) => (b.study_id === selectedStudy) - (a.study_id === selectedStudy) || a.study_id - b.study_id || a.code.localeCompare(b.code));
  if (changed("live", [rows, names, selectedStudy])) {
    body.innerHTML = "";
    for (const s of rows) {
      const r = body.insertRow();
      if (s.study_id === selectedStudy) r.className = "selected";
      cell(r, s.code);
      cell(r, names[s.study_id] || `study ${s.study_id}`);
      r.insertCell().innerHTML = s.connected ? '<span class="pill ok">yes</span>' : '<span class="pill">no</span>';
      const st = r.insertCell();
      st.textContent = s.stage;
      if (s.blocked) {
        const w = document.createElement("span");
        w.className = "pill warn"; w.textContent = "waiting for you"; w.title = s.blocked;
        st.append(" ", w);
        const why = document.createElement("div"); why.className = "small warn-text wrap"; why.textContent = s.blocked; st.appendChild(why);
      }
      cell(r, s.phase);
      cell(r, s.episodes !== null ? `${s.episodes_done} / ${s.episodes}${s.current_episode_steps !== null ? ` (step ${s.current_episode_steps})` : ""}` : "–");
      cell(r, s.episodes_done ? `${s.successes} / ${s.episodes_done} (${Math.round((100 * s.successes) / s.episodes_done)}%)` : "–");
      const cal = s.calibration;
      const v = cal && cal.validation;
      const cc = cell(r, cal ? (v ? `${pct(v.accuracy)} accuracy${cal.accepted ? "" : " (rejected)"}` : `${cal.n_samples} samples`) : "–");
      if (cal && !cal.accepted) cc.className = "warn-text";
      cell(r, fmt(s.frames.fps)); cell(r, `${fmt(s.frames.latency_p50_ms)} / ${fmt(s.frames.latency_p95_ms)}`);
      cell(r, s.frames.dropped); cell(r, s.frames.no_face); cell(r, fmt(s.tick_p95_ms, 2));
      const pc = cell(r, s.policy ? `${s.policy.updates} updates${s.policy.busy ? " (updating)" : ""}${s.policy.failures ? `, ${s.policy.failures} failed` : ""}` : "–");
      const g = s.policy && s.policy.guard;
      if (g) {
        const d = document.createElement("div");
        d.className = "small" + (g.swaps ? " warn-text" : " muted");
        d.dataset.guard = "1";
        d.textContent = guardText(g);
        pc.appendChild(d);
      }
    }
    if (!rows.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 14; c.className = "muted"; c.textContent = "No participant has connected since the server started."; }
  }
  $("liveStamp").textContent = `updated ${new Date().toLocaleTimeString()}`;
}

// The fine-tuning guard (interface/orbit/guard.py): its record, and whether it swapped back.
function guardText(g) {
  if (g.recording_start) return `guard: pretrained policy's record, ${g.window_episodes}/${g.window} episodes played (no fine-tuning yet)`;
  const best = g.champion_successes === null ? "best: first window pending" : `best ${g.champion_successes}/${g.window} (kept at episode ${g.champion_episode})`;
  const now = g.stretch_episodes ? `since then ${g.stretch_successes}/${g.stretch_episodes}` : `window ${g.window_successes}/${g.window_episodes}`;
  const swaps = g.swaps ? `, ${g.swaps} swap${g.swaps > 1 ? "s" : ""} back` : "";
  return `guard: ${best}, ${now}${swaps}${g.frozen ? ", fine-tuning frozen" : ""}`;
}

async function loadGuardEvents() {
  const body = $("guardEvents").tBodies[0];
  const rows = selectedStudy === null ? [] : await api(`/api/studies/${selectedStudy}/policy-events`);
  if (!changed("guardEvents", rows)) return;
  body.innerHTML = "";
  for (const e of rows) {
    const r = body.insertRow();
    const d = e.details || {};
    cell(r, e.code); cell(r, e.kind === "freeze" ? "swap back + freeze" : "swap back");
    cell(r, e.online_episode);
    cell(r, `${d.window_successes}/${d.window_episodes} vs ${d.champion_successes}/${d.champion_episodes}`);
    cell(r, d.p_value !== undefined ? d.p_value.toExponential(1) : "–");
    cell(r, d.champion_episode); cell(r, e.created_at ? new Date(e.created_at).toLocaleString() : "–");
  }
  if (!rows.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 7; c.className = "muted"; c.textContent = "No swap back: fine-tuning has not fallen clearly below its best."; }
}

async function loadJobs() {
  const jobs = await api("/api/jobs");
  const body = $("jobs").tBodies[0];
  const names = Object.fromEntries(studies.map((s) => [s.id, s.name]));
  if (!changed("jobs", [jobs.map((j) => [j.id, j.status, j.log_tail.slice(-1)]), names])) return;
  body.innerHTML = "";
  for (const j of jobs) {
    const r = body.insertRow();
    cell(r, j.id); cell(r, j.kind); cell(r, names[j.study_id] || j.study_id);
    r.insertCell().innerHTML = `<span class="pill ${j.status === "done" ? "ok" : j.status === "failed" ? "bad" : "warn"}">${j.status}</span>`;
    cell(r, j.out, "mono"); cell(r, (j.log_tail || []).slice(-1)[0] || "", "mono small");
  }
  if (!jobs.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 6; c.className = "muted"; c.textContent = "No job started."; }
}

async function refresh() {
  if (!token) return;
  try { await loadStudies(); await loadStudy(); renderPretrainSource(); await loadLive(); await loadGuardEvents(); await loadJobs(); setAuth(true); showError(null); } catch (e) { showError(e); }
}

// One poll at a time (a slow server must not pile requests up), every second.
function startPolling() {
  stopPolling();
  pollTimer = setInterval(async () => {
    if (!token || polling) return;
    polling = true;
    try { await refresh(); } finally { polling = false; }
  }, 1000);
}
function stopPolling() { if (pollTimer !== null) clearInterval(pollTimer); pollTimer = null; }

async function useToken() {
  try { await loadProtocols(); await refresh(); if ($("authState").classList.contains("ok")) startPolling(); } catch (e) { showError(e); }
}

// ---------------------------------------------------------------- actions
$("tokenForm").onsubmit = async (ev) => {
  ev.preventDefault();
  token = $("token").value.trim();
  sessionStorage.setItem("orbitToken", token);
  for (const k of Object.keys(rendered)) delete rendered[k];
  await useToken();
};
$("protocolSelect").onchange = describeProtocol;
$("pretrainSource").onchange = describePretraining;
$("pretrainScale").onchange = describePretraining;
$("pretrainCenter").onchange = describePretraining;
$("btnCheckProtocol").onclick = checkProtocol;
$("protocolFile").onchange = async (ev) => {
  const f = ev.target.files[0];
  if (!f) return;
  $("protocolText").value = await f.text();
  $("protocolFormat").value = f.name.endsWith(".json") ? "json" : "toml";
  await checkProtocol();
};
$("createStudy").onsubmit = async (ev) => {
  ev.preventDefault();
  const v = $("protocolSelect").value;
  const protocol = v === "__custom__" ? customProtocol.document : v;
  try {
    const s = await api("/api/studies", { method: "POST", body: JSON.stringify({ name: $("studyName").value, protocol }) });
    selectedStudy = s.id; $("studyName").value = ""; await refresh();
  } catch (e) { showError(e); }
};
$("addParticipant").onsubmit = async (ev) => {
  ev.preventDefault();
  if (selectedStudy === null) return showError("create or open a study first");
  try {
    const p = await api(`/api/studies/${selectedStudy}/participants`, { method: "POST", body: JSON.stringify({ code: $("participantCode").value }) });
    showLink(`Link for ${p.code} (order ${p.order.join(" → ")}), shown only now: `, p.link);
    $("participantCode").value = ""; await refresh();
  } catch (e) { showError(e); }
};
// A participant link, shown once (at registration or re-issue), with its copy button.
function showLink(text, link) {
  $("newLink").textContent = text;
  const a = document.createElement("a"); a.href = link; a.textContent = link; a.target = "_blank"; a.id = "newLinkHref";
  $("newLink").appendChild(a);
  $("btnCopyLink").dataset.link = link;
  $("btnCopyLink").textContent = "Copy link";
  $("btnCopyLink").classList.remove("hidden");
  $("newLinkBox").classList.remove("hidden");
}
$("btnCopyLink").onclick = async () => {
  const link = $("btnCopyLink").dataset.link;
  try { await navigator.clipboard.writeText(link); $("btnCopyLink").textContent = "Copied"; }
  catch {  // no clipboard permission (plain http on another host): select it for Ctrl+C
    const range = document.createRange(); range.selectNodeContents($("newLinkHref"));
    const sel = getSelection(); sel.removeAllRanges(); sel.addRange(range);
    $("btnCopyLink").textContent = "Selected: press Ctrl+C";
  }
};
$("btnPretrain").onclick = async () => {
  if (selectedStudy === null) return showError("open a study first");
  try {
    await api(`/api/studies/${selectedStudy}/pretrain`, { method: "POST", body: JSON.stringify({ source_study: $("pretrainSource").value, scale: $("pretrainScale").value, center: $("pretrainCenter").checked }) });
    await loadJobs();
  } catch (e) { showError(e); }
};

if (token) { $("token").value = token; useToken(); }
