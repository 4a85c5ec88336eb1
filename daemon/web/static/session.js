// The guided session: set-up, pre-flight check list, confirmation, live progress, pause/resume.
// Live values come over the API's WebSocket (/api/v1/events); while it is down the page polls.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const initial = JSON.parse($("initial").textContent || "{}");
  const PAUSABLE = new Set(["ramping", "settling", "recording"]);
  const STATE_TEXT = {
    idle: "idle", checking: "checking the stream and the belt", ready: "ready: waiting for your confirmation",
    ramping: "belt ramping", settling: "belt settling", recording: "recording steps",
    waiting: "mocap stream lost: waiting for it (the stage is repeated from zero once it is back)", pausing: "pausing: belt ramps down",
    paused: "paused", ramp_down: "all stages recorded: belt ramps down", scoring: "scoring", done: "done", aborted: "aborted",
  };
  const FIXES = [
    [/no skeleton/i, "Create or calibrate the subject's skeleton in the mocap software and stream it."],
    [/no stream|frame\(s\) in/i, "Start the live stream in the mocap software; check the network address in the lab profile."],
    [/frame rate/i, "Check the frame rate set in the mocap software and the network load."],
    [/dropped/i, "Frames are lost: use a wired link or a dedicated network card; check the mocap PC's load."],
    [/treadmill held|fault|estop/i, "Clear the fault or release the emergency stop on the treadmill, then reset the controller."],
    [/not stopped|belt is running/i, "Stop the belt with the treadmill's own control before a session."],
    [/treadmill:/i, "The belt controller does not answer: check that it is on and its cable and address."],
    [/nominal frame rate unknown/i, "Set frame_rate_hz in [system] of the lab profile."],
  ];

  let sessionId = initial.session ? initial.session.id : null;
  let state = initial.session ? initial.session.state : null;
  let protocolStages = initial.session && initial.session.protocol ? initial.session.protocol.stages || [] : [];
  let ws = null;
  let wsOpen = false;
  let wsRetry = 500;
  let pollTimer = null;
  let preflightTimer = null;
  let blocking = ["loading"];
  let skeleton = null;
  let drawPending = false;
  let finished = false;

  // -- rendering ---------------------------------------------------------------------------------

  function text(id, value) { const el = $(id); if (el) el.textContent = value; }
  function num(value, digits) { return value === null || value === undefined || Number.isNaN(value) ? "—" : Number(value).toFixed(digits); }

  function setState(next, reason) {
    const changed = next !== state;
    state = next;
    const el = $("state");
    el.textContent = next || "";
    el.dataset.state = next || "";
    if (reason !== undefined) text("state-reason", reason ? "— " + reason : "");
    MB.setActive(sessionId, state);
    $("pause").disabled = !PAUSABLE.has(state);
    $("resume").disabled = state !== "paused";
    $("confirm-panel").hidden = state !== "ready";
    if (state !== "ready") { $("secured").checked = false; $("confirm").disabled = true; }
    const ended = MB.TERMINAL.has(state);
    $("results-link").hidden = !ended;
    $("results-link").href = "/sessions/" + sessionId;
    $("new-session").hidden = !ended;
    $("setup").hidden = !ended && sessionId !== null;
    if (ended) startPreflight();
    if (changed && next) MB.announce("Session " + sessionId + ": " + (STATE_TEXT[next] || next) + (reason ? ". " + reason : ""));
    if (state === "ready" && changed) $("secured").focus();
  }

  function showFailures(reason) {
    const box = $("check-failures");
    if (!reason || !/checks failed/i.test(reason)) { box.hidden = true; return; }
    const items = reason.replace(/^.*checks failed:\s*/i, "").split(/;\s*/);
    box.innerHTML = "";
    const h = document.createElement("h3");
    h.textContent = "The daemon's checks failed; the belt did not move.";
    box.appendChild(h);
    const ul = document.createElement("ul");
    for (const item of items) {
      const li = document.createElement("li");
      const fix = FIXES.find(([re]) => re.test(item));
      li.innerHTML = "<strong></strong> <span></span>";
      li.querySelector("strong").textContent = item;
      li.querySelector("span").textContent = fix ? "What to do: " + fix[1] : "";
      ul.appendChild(li);
    }
    box.appendChild(ul);
    box.hidden = false;
  }

  function addJournal(t) {
    const li = document.createElement("li");
    const time = document.createElement("time");
    time.textContent = (t.at || "").replace("T", " ").slice(11, 19);
    li.appendChild(time);
    li.appendChild(document.createTextNode(" " + t.source + " → "));
    const strong = document.createElement("strong");
    strong.textContent = t.target;
    li.appendChild(strong);
    li.appendChild(document.createTextNode(": " + (t.reason || "")));
    const list = $("journal");
    list.appendChild(li);
    while (list.children.length > 30) list.removeChild(list.firstChild);
  }

  function renderHealth(h) {
    if (!h) return;
    text("health-rate", num(h.rate_hz, 1));
    text("health-nominal", h.nominal_rate_hz ? num(h.nominal_rate_hz, 0) : "—");
    text("health-dropped", h.dropped || 0);
    text("health-drop", num(100 * (h.drop_fraction || 0), 2));
    text("health-frames", h.frames || 0);
  }

  function renderQuality(q) {
    if (!q) return;
    const pca = q.pca_efficiency || {};
    const ent = q.entropy_bits || {};
    for (const side of ["left", "right"]) {
      text("q-pca-" + side, pca[side] === undefined || pca[side] === null ? "—" : num(100 * pca[side], 2));
      text("q-h-" + side, ent[side] === undefined || ent[side] === null ? "—" : num(ent[side], 2));
    }
    const steps = q.steps !== undefined ? q.steps : (q.n_steps !== undefined ? q.n_steps : null);
    text("q-note", steps !== null && typeof steps !== "object" ? "over " + steps + " steps" : "running estimate");
  }

  function renderProgress(p) {
    if (!p) return;
    if (p.state && p.state !== state) setState(p.state);
    if (p.stage === null || p.stage === undefined) {
      text("stage", state === "ready" || state === "checking" ? "not started" : "—");
    } else {
      text("stage", (p.stage + 1) + " of " + p.stages + ": " + (p.stage_name || "") + (p.attempt > 1 ? " (attempt " + p.attempt + ")" : ""));
    }
    const belt = p.belt || {};
    text("belt-actual", num(belt.actual_kmh, 2));
    text("belt-target", num(belt.target_kmh, 2));
    text("belt-state", belt.state || "—");
    const steps = p.steps || { left: 0, right: 0 };
    const target = p.steps_target;
    const perSide = target ? Math.ceil(target / 2) : 1;
    for (const side of ["left", "right"]) {
      const bar = $("steps-" + side);
      bar.max = perSide;
      bar.value = Math.min(steps[side] || 0, perSide);
      text("steps-" + side + "-n", (steps[side] || 0) + (target ? " of " + perSide : ""));
    }
    text("steps-counted", p.steps_counted || 0);
    text("steps-target", target === null || target === undefined ? "—" : target);
    text("stage-note", p.warmup_steps ? p.warmup_steps + " warm-up step(s) not counted" : "");
    const gap = p.stream_gap;
    if (gap) {
      text("stage-note", "Mocap stream lost (" + gap.cause + "): waiting " + num(gap.waited_s, 0) + " of " +
        num(gap.limit_s, 0) + " s for it" + (gap.stage === null ? "" : "; the stage is then repeated from zero steps") +
        (gap.unhealthy ? " (frames back, not yet healthy: " + gap.unhealthy + ")" : ""));
    }
    renderHealth(p.health);
    renderQuality(p.quality);
  }

  // -- the stick figure --------------------------------------------------------------------------

  function drawSkeleton() {
    drawPending = false;
    const canvas = $("stick");
    const ctx = canvas.getContext("2d");
    const w = canvas.width, h = canvas.height;
    ctx.fillStyle = "#ffffff";
    ctx.fillRect(0, 0, w, h);
    if (!skeleton || !skeleton.joints || !skeleton.joints.length) return;
    const joints = skeleton.joints, parents = skeleton.parents || [];
    const panels = [[0, 2, "x–z"], [1, 2, "y–z"]];
    const scale = (h - 30) / 2.1;  // 2.1 m over the panel height
    panels.forEach(([a, b, label], i) => {
      const x0 = (w / 2) * i + w / 4;
      const root = joints[0];
      ctx.strokeStyle = "#888"; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo((w / 2) * i + 10, h - 15); ctx.lineTo((w / 2) * (i + 1) - 10, h - 15); ctx.stroke();
      ctx.fillStyle = "#333"; ctx.font = "12px system-ui, sans-serif"; ctx.fillText(label, (w / 2) * i + 12, 16);
      const px = (p) => [x0 + (p[a] - root[a]) * scale, h - 15 - p[b] * scale];
      ctx.strokeStyle = "#0b4f8a"; ctx.lineWidth = 3; ctx.lineCap = "round";
      for (let j = 0; j < joints.length; j++) {
        const parent = parents[j];
        if (parent === undefined || parent < 0 || !joints[parent]) continue;
        const [x1, y1] = px(joints[parent]);
        const [x2, y2] = px(joints[j]);
        ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); ctx.stroke();
      }
      ctx.fillStyle = "#b3261e";
      for (const p of joints) { const [x, y] = px(p); ctx.fillRect(x - 2, y - 2, 4, 4); }
    });
    text("stick-note", joints.length + " joints, ~30 frames per second");
  }

  function onSkeleton(data) {
    skeleton = data;
    $("stick").dataset.frames = String((Number($("stick").dataset.frames) || 0) + 1);
    if (!drawPending) { drawPending = true; window.requestAnimationFrame(drawSkeleton); }
  }

  // -- the session's events ----------------------------------------------------------------------

  function adopt(id) {
    if (id === sessionId) return;
    sessionId = id;
    finished = false;
    text("live-id", id);
    $("journal").innerHTML = "";
    $("check-failures").hidden = true;
    $("live").hidden = false;
    refresh();
  }

  function onEvent(msg) {
    if (!msg || !msg.kind) return;
    if (msg.session !== undefined && msg.session !== null && msg.session !== sessionId) {
      if (msg.kind !== "transition" && msg.kind !== "session") return;
      adopt(msg.session);  // a session started elsewhere (another tab, the API): follow it
    }
    const d = msg.data || {};
    switch (msg.kind) {
      case "transition":
        addJournal(d);
        setState(d.target, d.reason);
        showFailures(d.target === "idle" || d.target === "aborted" ? d.reason : null);
        break;
      case "progress": renderProgress(d); break;
      case "health": renderHealth(d); break;
      case "quality": renderQuality(d); break;
      case "skeleton": onSkeleton(d); break;
      case "stage": text("stage-note", "stage " + (d.name || d.index) + " recorded"); break;
      case "session":
        if (d.event === "finished") {
          finished = true;
          if (d.state && d.state !== state) setState(d.state, d.reason);
          updateStart();
          text("results-link", d.scored ? "Results of this session" : "Results of this session (not scored" + (d.score_error ? ": " + d.score_error : "") + ")");
          MB.announce("Session " + sessionId + " finished" + (d.scored ? ": scores stored." : "."));
        }
        break;
      default: break;
    }
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    const token = MB.token();
    ws = new WebSocket(scheme + location.host + MB.API + "/events" + (token ? "?token=" + encodeURIComponent(token) : ""));
    ws.addEventListener("open", () => {
      wsOpen = true; wsRetry = 500;
      const conn = $("conn"); conn.dataset.ws = "1"; conn.textContent = "live";
      refresh();  // events missed while disconnected: take the state from the API once
    });
    ws.addEventListener("message", (ev) => {
      try { onEvent(JSON.parse(ev.data)); } catch (e) { /* one bad message is skipped */ }
    });
    ws.addEventListener("close", () => {
      wsOpen = false;
      const conn = $("conn"); delete conn.dataset.ws; conn.textContent = "reconnecting…";
      window.setTimeout(connect, wsRetry);
      wsRetry = Math.min(wsRetry * 2, 5000);
    });
  }

  async function refresh() {
    if (sessionId === null) return;
    try {
      const detail = await MB.call("GET", "/sessions/" + sessionId);
      text("live-system", detail.system); text("live-subject", detail.subject);
      if (detail.protocol && detail.protocol.stages) protocolStages = detail.protocol.stages;
      const journal = detail.journal || [];
      const last = journal.length ? journal[journal.length - 1] : null;
      if ($("journal").children.length === 0) journal.slice(-8).forEach(addJournal);
      setState(detail.state, last ? last.reason : "");
      if (last) showFailures(last.target === "idle" || last.target === "aborted" ? last.reason : (journal.find((j) => j.target === "idle") || {}).reason);
      if (detail.live) renderProgress(detail.live);
    } catch (e) { /* the next poll tries again */ }
  }

  function poll() {
    window.clearTimeout(pollTimer);
    pollTimer = window.setTimeout(async () => {
      if (!wsOpen && sessionId !== null && !MB.TERMINAL.has(state)) await refresh();
      poll();
    }, 1000);
  }

  // -- set-up and the pre-flight check list ------------------------------------------------------

  function selectedProfile() {
    const opt = $("profile").selectedOptions[0];
    return opt && opt.value ? opt.dataset : null;
  }

  function renderChecklist(answer) {
    const items = answer.items.slice();
    const profile = selectedProfile();
    if (profile) {
      const source = answer.source ? answer.source.name : null;
      const driver = answer.treadmill ? answer.treadmill.driver : null;
      const mismatch = [];
      if (profile.source && source && profile.source !== source) mismatch.push("source " + profile.source + " (running: " + source + ")");
      if (profile.treadmill && driver && profile.treadmill !== driver) mismatch.push("treadmill " + profile.treadmill + " (running: " + driver + ")");
      items.unshift({
        key: "profile", label: "Lab profile matches the hardware", ok: mismatch.length === 0,
        detail: mismatch.length ? "the profile names " + mismatch.join(", ") : $("profile").value,
        fix: "restart the daemon with this profile: mocapbench serve --config " + $("profile").value,
      });
    }
    renderItems($("checklist"), items);
    blocking = items.filter((i) => i.ok === false).map((i) => i.key);
    const t = answer.treadmill;
    if (t && (sessionId === null || MB.TERMINAL.has(state))) {
      // no engine publishes the belt now: show it as the daemon reads it back
      text("belt-actual", num(t.actual_kmh, 2));
      text("belt-target", num(t.target_kmh === null || t.target_kmh === undefined ? 0 : t.target_kmh, 2));
      text("belt-state", t.state || "—");
    }
    updateStart();
  }

  // one green/red list with the fix under each red item (pre-flight and diagnosis alike)
  function renderItems(list, items) {
    list.innerHTML = "";
    for (const item of items) {
      const li = document.createElement("li");
      li.className = item.ok === true ? "ok" : item.ok === false ? "bad" : "unknown";
      li.dataset.key = item.key;
      const mark = item.ok === true ? "✔ OK" : item.ok === false ? "✘ Not ready" : "? Unknown";
      li.innerHTML = '<span class="mark"></span> <strong></strong>: <span class="detail"></span>';
      li.querySelector(".mark").textContent = mark;
      li.querySelector("strong").textContent = item.label;
      li.querySelector(".detail").textContent = item.detail;
      if (item.ok === false && item.fix) {
        const fix = document.createElement("p");
        fix.className = "fix";
        fix.textContent = "What to do: " + item.fix;
        li.appendChild(fix);
      }
      list.appendChild(li);
    }
  }

  async function diagnose() {
    $("diagnose").disabled = true;
    text("diagnosis-state", "checking (a few seconds)…");
    try {
      const response = await fetch("/api/v1/sources/diagnosis", { cache: "no-store" });
      const answer = await response.json();
      renderItems($("diagnosis"), answer.steps || []);
      text("diagnosis-state", answer.ok ? "every step is green" : "fix the first red step first");
    } catch (e) {
      text("diagnosis-state", "the daemon did not answer: " + e);
    } finally {
      $("diagnose").disabled = false;
    }
  }

  function updateStart() {
    const running = sessionId !== null && !MB.TERMINAL.has(state);
    const finishing = sessionId !== null && MB.TERMINAL.has(state) && !finished;
    const formOk = $("setup-form").checkValidity();
    $("start").disabled = running || finishing || blocking.length > 0 || !formOk;
    text("start-why", running ? "a session is running"
      : finishing ? "session " + sessionId + " is finishing (recordings closed, scores stored)"
      : blocking.length ? "fix the red items first"
      : !formOk ? "fill in the subject and the operator" : "");
  }

  async function preflightOnce() {
    try {
      const response = await fetch("/web/preflight", { cache: "no-store" });
      if (response.ok) renderChecklist(await response.json());
    } catch (e) { /* next time */ }
  }

  function startPreflight() {
    if (preflightTimer !== null) return;
    const tick = async () => {
      if ($("setup").hidden) { preflightTimer = null; return; }
      await preflightOnce();
      preflightTimer = window.setTimeout(tick, 1000);
    };
    preflightTimer = window.setTimeout(tick, 0);
  }

  function showStages() {
    const opt = $("protocol").selectedOptions[0];
    const protocol = (initial.protocols || []).find((p) => opt && p.name === opt.value);
    if (!protocol) return;
    const list = $("protocol-stages");
    list.innerHTML = "";
    for (const st of protocol.stages || []) {
      const li = document.createElement("li");
      li.textContent = st.name + ": " + st.steps + " steps at " + st.speed_kmh + " km/h";
      list.appendChild(li);
    }
  }

  async function start() {
    const form = $("setup-form");
    if (!form.reportValidity()) return;
    $("start").disabled = true;
    const body = {
      subject: $("subject").value.trim(), operator: $("operator").value.trim(),
      system: $("system").value.trim(), protocol: $("protocol").value,
    };
    localStorage.setItem("mocapbench.operator", body.operator);
    try {
      const created = await MB.act("/sessions", body);
      sessionId = null;
      adopt(created.id);
      setState(created.state, "session created");
      await MB.act("/sessions/" + created.id + "/start");
    } catch (e) {
      updateStart();
      MB.announce("Could not start: " + e.detail);
      text("start-why", "could not start: " + e.detail);
    }
  }

  async function action(path, body, what) {
    try { await MB.act("/sessions/" + sessionId + "/" + path, body); }
    catch (e) { MB.announce(what + " failed: " + e.detail); text("state-reason", "— " + what + " failed: " + e.detail); }
  }

  document.addEventListener("DOMContentLoaded", () => {
    const saved = localStorage.getItem("mocapbench.operator");
    if (saved && !$("operator").value) $("operator").value = saved;
    $("profile").addEventListener("change", () => {
      const p = selectedProfile();
      if (p && p.system) $("system").value = p.system;
      if (p && p.protocol && [...$("protocol").options].some((o) => o.value === p.protocol)) { $("protocol").value = p.protocol; showStages(); }
      preflightOnce();
    });
    $("protocol").addEventListener("change", showStages);
    $("setup-form").addEventListener("input", updateStart);
    $("setup-form").addEventListener("submit", (ev) => { ev.preventDefault(); start(); });
    $("start").addEventListener("click", start);
    $("diagnose").addEventListener("click", diagnose);
    $("secured").addEventListener("change", () => { $("confirm").disabled = !$("secured").checked || state !== "ready"; });
    $("confirm").addEventListener("click", () => {
      if (!$("secured").checked) return;
      $("confirm").disabled = true;
      action("confirm", {}, "Confirm");
    });
    $("pause").addEventListener("click", () => action("pause", {}, "Pause"));
    $("resume").addEventListener("click", () => action("resume", {}, "Resume"));
    $("new-session").addEventListener("click", () => {
      sessionId = null; state = null; MB.setActive(null, null);
      $("live").hidden = true; $("setup").hidden = false; $("subject").focus(); startPreflight();
    });
    if (initial.session) {
      if (initial.session.journal) { $("journal").innerHTML = ""; initial.session.journal.forEach(addJournal); }
      setState(initial.session.state, "");
      if (initial.session.live) renderProgress(initial.session.live);
      refresh();
    }
    MB.onHealth((health) => {
      // the daemon holds no session any more: the last one has finished storing its results
      if ((health.session === null || health.session === undefined) && sessionId !== null && MB.TERMINAL.has(state) && !finished) {
        finished = true;
        updateStart();
      }
    });
    if ($("setup").hidden === false) startPreflight();
    connect();
    poll();
  });
})();
