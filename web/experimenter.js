// Experimenter page: studies, participants and their links, live sessions, jobs, export.
// Every /api call carries the token given at server start-up (kept in sessionStorage).
"use strict";

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem("orbitToken") || new URLSearchParams(location.hash.slice(1)).get("token") || "";
let selectedStudy = null;
let protocols = [];

async function api(path, opts = {}) {
  const res = await fetch(path, {
    ...opts,
    headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}`, ...(opts.headers || {}) },
  });
  if (res.status === 401) { setAuth(false); throw new Error("the token was refused"); }
  const body = res.headers.get("content-type")?.includes("json") ? await res.json() : await res.text();
  if (!res.ok) throw new Error(typeof body === "object" ? (typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)) : body);
  return body;
}

function setAuth(ok) { const a = $("authState"); a.className = `pill ${ok ? "ok" : "bad"}`; a.textContent = ok ? "token accepted" : "token refused"; }
function showError(e) { $("err").textContent = e ? String(e.message || e) : ""; }
function cell(row, text, cls) { const c = row.insertCell(); c.textContent = text ?? "–"; if (cls) c.className = cls; return c; }
const fmt = (v, d = 1) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

async function loadProtocols() {
  protocols = await api("/api/protocols");
  const sel = $("protocolSelect");
  sel.innerHTML = "";
  for (const p of protocols) { const o = document.createElement("option"); o.value = p.name; o.textContent = p.name; sel.appendChild(o); }
  describeProtocol();
}

function describeProtocol() {
  const p = protocols.find((x) => x.name === $("protocolSelect").value);
  $("protocolInfo").textContent = p ? `${p.title}: ` + p.phases.map((ph) => `${ph.id} = ${ph.interface}${ph.finetune ? " (fine-tuned)" : ""}, ${ph.sessions > 1 ? ph.sessions + " x " : ""}${ph.episodes} episodes`).join("; ") + (p.counterbalance ? "; order counterbalanced" : "") : "";
}

async function loadStudies() {
  const studies = await api("/api/studies");
  const body = $("studies").tBodies[0];
  body.innerHTML = "";
  for (const s of studies) {
    const r = body.insertRow();
    cell(r, s.id); cell(r, s.name); cell(r, s.protocol); cell(r, s.participants);
    const b = document.createElement("button");
    b.className = "secondary"; b.textContent = selectedStudy === s.id ? "selected" : "open";
    b.onclick = () => { selectedStudy = s.id; refresh(); };
    r.insertCell().appendChild(b);
  }
  if (selectedStudy === null && studies.length) selectedStudy = studies[studies.length - 1].id;
}

async function loadStudy() {
  const body = $("participants").tBodies[0];
  body.innerHTML = "";
  if (selectedStudy === null) { $("studyTitle").textContent = "Participants (create a study first)"; return; }
  const s = await api(`/api/studies/${selectedStudy}`);
  $("studyTitle").textContent = `Participants of “${s.name}” (${s.protocol.name})`;
  for (const p of s.participants) {
    const r = body.insertRow();
    cell(r, p.code); cell(r, p.order.join(" → ")); cell(r, `${p.episodes_done} / ${p.total_episodes}`); cell(r, p.successes);
    const c = cell(r, "shown once; ", "muted small");
    linkButton(c, "new link", async () => {
      const n = await api(`/api/studies/${selectedStudy}/participants/${p.participant_id}/link`, { method: "POST" });
      $("newLink").textContent = `New link for ${n.code} (the old one no longer works): ${n.link}`;
    });
    linkButton(c, "revoke", async () => {
      if (!confirm(`Revoke the link of ${p.code}? It stops working at once.`)) return;
      await api(`/api/studies/${selectedStudy}/participants/${p.participant_id}/revoke`, { method: "POST" });
      $("newLink").textContent = `The link of ${p.code} is revoked (issue a new one to continue).`;
    });
  }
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

async function loadLive() {
  const rows = await api("/api/live" + (selectedStudy !== null ? `?study_id=${selectedStudy}` : ""));
  const body = $("live").tBodies[0];
  body.innerHTML = "";
  for (const s of rows) {
    const r = body.insertRow();
    cell(r, s.code);
    r.insertCell().innerHTML = s.connected ? '<span class="pill ok">yes</span>' : '<span class="pill">no</span>';
    cell(r, s.stage); cell(r, s.phase);
    cell(r, s.episodes !== null ? `${s.episodes_done} / ${s.episodes}${s.current_episode_steps !== null ? ` (step ${s.current_episode_steps})` : ""}` : "–");
    cell(r, s.episodes_done ? `${s.successes} / ${s.episodes_done} (${Math.round((100 * s.successes) / s.episodes_done)}%)` : "–");
    cell(r, fmt(s.frames.fps)); cell(r, `${fmt(s.frames.latency_p50_ms)} / ${fmt(s.frames.latency_p95_ms)}`);
    cell(r, s.frames.dropped); cell(r, s.frames.no_face); cell(r, fmt(s.tick_p95_ms, 2));
    cell(r, s.policy ? `${s.policy.updates} updates${s.policy.busy ? " (updating)" : ""}${s.policy.failures ? `, ${s.policy.failures} failed` : ""}` : "–");
  }
  if (!rows.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 12; c.className = "muted"; c.textContent = "No participant is connected yet."; }
  $("liveStamp").textContent = `updated ${new Date().toLocaleTimeString()}`;
}

async function loadJobs() {
  const jobs = await api("/api/jobs");
  const body = $("jobs").tBodies[0];
  body.innerHTML = "";
  for (const j of jobs) {
    const r = body.insertRow();
    cell(r, j.id); cell(r, j.kind); cell(r, j.study_id);
    r.insertCell().innerHTML = `<span class="pill ${j.status === "done" ? "ok" : j.status === "failed" ? "bad" : "warn"}">${j.status}</span>`;
    cell(r, j.out, "mono"); cell(r, (j.log_tail || []).slice(-1)[0] || "", "mono small");
  }
  if (!jobs.length) { const r = body.insertRow(); const c = r.insertCell(); c.colSpan = 6; c.className = "muted"; c.textContent = "No job started."; }
}

async function refresh() {
  if (!token) return;
  try { await loadStudies(); await loadStudy(); await loadLive(); await loadJobs(); setAuth(true); showError(null); } catch (e) { showError(e); }
}

$("tokenForm").onsubmit = async (ev) => {
  ev.preventDefault();
  token = $("token").value.trim();
  sessionStorage.setItem("orbitToken", token);
  try { await loadProtocols(); await refresh(); } catch (e) { showError(e); }
};
$("protocolSelect").onchange = describeProtocol;
$("createStudy").onsubmit = async (ev) => {
  ev.preventDefault();
  try {
    const s = await api("/api/studies", { method: "POST", body: JSON.stringify({ name: $("studyName").value, protocol: $("protocolSelect").value }) });
    selectedStudy = s.id; $("studyName").value = ""; await refresh();
  } catch (e) { showError(e); }
};
$("addParticipant").onsubmit = async (ev) => {
  ev.preventDefault();
  if (selectedStudy === null) return showError("create or open a study first");
  try {
    const p = await api(`/api/studies/${selectedStudy}/participants`, { method: "POST", body: JSON.stringify({ code: $("participantCode").value }) });
    $("newLink").textContent = `Link for ${p.code} (order ${p.order.join(" → ")}): ${p.link}`;
    $("participantCode").value = ""; await refresh();
  } catch (e) { showError(e); }
};
$("btnPretrain").onclick = async () => {
  if (selectedStudy === null) return showError("open a study first");
  try { await api(`/api/studies/${selectedStudy}/pretrain`, { method: "POST", body: JSON.stringify({ scale: $("pretrainScale").value }) }); await loadJobs(); } catch (e) { showError(e); }
};

if (token) { $("token").value = token; loadProtocols().then(refresh).catch(showError); }
setInterval(() => { if (token) loadLive().then(loadJobs).catch(showError); }, 1000);
