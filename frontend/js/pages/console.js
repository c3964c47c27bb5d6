// Console page (/console, /console?live=ID): the wizard runs a DTT session through the robot.
// Record mode logs a teleoperated demonstration; Assist mode (paper §V-A) shows the robot's
// suggestion with its certainty and evidence, and the wizard accepts (Enter/space), picks an
// alternative (1-9) or any behavior (/ to search). A suggestion is shown the moment the
// participant's phrase (or gesture) arrives, marked provisional while their response may still
// change it, then final. State arrives by WebSocket push; a reload resumes the session (its id
// is in the URL).
import { api } from "../api.js";
import { clear, h, quoted, seconds } from "../dom.js";
import { LiveSocket } from "../console/socket.js";
import { SkeletonView } from "../console/skeleton.js";

const REWARDS = [["game", "G"], ["video", "V"], ["song", "S"]];
const MATCH = { full: "full history", softened: "softened history", none: "no matching history" };
// What each protocol role means for the participant's response (backend ROLES).
const READ_AS = {
  consequence: "a right answer",
  opener: "a wrong answer",
  prompt: "no answer",
  End: "time to stop",
};

// The pooled vote on the participant's response, in words: what it was read as, how sure,
// and the measurements it rests on (so a wizard can see why, not only what).
function responseReading(r) {
  if (!r) return null;
  const ranked = Object.entries(r.roles).sort((a, b) => b[1] - a[1]);
  const f = r.features || {};
  const seen = [f.spoke ? "spoke" : "silent"];
  if (f.moved !== undefined) seen.push(f.moved > 0.25 ? "hands moved" : "hands at rest");
  if (f.still_for_s !== undefined) seen.push(`still ${f.still_for_s.toFixed(1)} s`);
  const gesture = Math.max(f.rewarded_gesture_in_child ?? -1, f.child_gesture_in_rewarded ?? -1);
  if (gesture >= 0) seen.push(`gesture ${(100 * gesture).toFixed(0)}% like a rewarded one`);
  if (f.rewarded_answer_match !== undefined && f.spoke) {
    seen.push(`words ${(100 * f.rewarded_answer_match).toFixed(0)}% like a rewarded answer, ${(100 * (f.wrong_answer_match ?? 0)).toFixed(0)}% like a wrong one`);
  }
  const skills = new Set((r.examples || []).map((x) => x.skill)).size;
  return h("p", { class: "reading", id: "cs-reading" },
    h("b", {}, r.after === "consequence" ? "After the consequence: " : "Response read as "),
    ranked.filter(([, v]) => v >= 0.05).map(([role, v]) => `${READ_AS[role] || role} ${(100 * v).toFixed(0)}%`).join(" · "),
    h("span", { class: "muted" }, ` — ${seen.join(", ")}; ${(r.examples || []).length} demonstrations of ${skills} skill${skills === 1 ? "" : "s"} voted`));
}

function linkStyles() {
  if (!document.querySelector('link[href="/static/console.css"]')) {
    document.head.append(h("link", { rel: "stylesheet", href: "/static/console.css" }));
  }
}

export async function render(root) {
  linkStyles();
  const id = new URLSearchParams(location.search).get("live");
  if (id) {
    try {
      const live = await api(`/api/v1/live/${encodeURIComponent(id)}`);
      if (live.status !== "ended") return runLive(root, live);
      return showEnded(root, live);
    } catch (e) {
      return setup(root, `Live session ${id}: ${e.message}`);
    }
  }
  return setup(root);
}

// --------------------------------------------------------------------------- setup

async function setup(root, message = "") {
  const [models, participants, running] = await Promise.all([
    api("/api/v1/models").catch(() => []),
    api("/api/v1/participants").catch(() => []),
    api("/api/v1/live?status=active").catch(() => []),
  ]);
  const ready = models.filter((m) => m.status === "ready");
  const els = {
    mode: h("fieldset", { class: "modes" },
      h("legend", {}, "Mode"),
      h("label", {}, h("input", { type: "radio", name: "mode", value: "assist", checked: true }), " Assist: the robot suggests, you confirm (§V-A)"),
      h("label", {}, h("input", { type: "radio", name: "mode", value: "record" }), " Record: you teleoperate, a demonstration is recorded (§III-C)")),
    participant: h("input", { id: "cs-participant", list: "cs-participants", required: true, autocomplete: "off", placeholder: "e.g. P01", pattern: "[A-Za-z0-9_.-]+" }),
    model: h("select", { id: "cs-model" }, ready.map((m) => h("option", { value: m.id, selected: m.active }, `${m.name || "model"} v${m.version} (id ${m.id})${m.active ? " · active" : ""}`))),
    skills: h("fieldset", { class: "skills", id: "cs-skills" }, h("legend", {}, "Target skills today")),
    simulated: h("input", { type: "checkbox", id: "cs-sim" }),
    window: h("input", { type: "number", id: "cs-window", min: 1, max: 30, step: 0.5, placeholder: "6" }),
    auto: h("input", { type: "number", id: "cs-auto", min: 0.5, max: 60, step: 0.5, placeholder: "off" }),
    start: h("button", { type: "submit", class: "primary", id: "cs-start" }, "Start session"),
    error: h("p", { class: "error", role: "alert" }, message),
  };
  const loadSkills = async () => {
    clear(els.skills, h("legend", {}, "Target skills today"));
    if (!els.model.value) {
      els.skills.append(h("p", { class: "muted" }, "No model yet: learn one (tlfd learn), or use Record mode."));
      return;
    }
    const tree = await api(`/api/v1/models/${els.model.value}`);
    for (const s of tree.skills) {
      els.skills.append(h("label", {}, h("input", { type: "checkbox", value: s.id, checked: true }), ` ${s.name}`, h("span", { class: "muted" }, ` (${s.n_trials} trials)`)));
    }
  };
  els.model.addEventListener("change", loadSkills);
  const form = h("form", { class: "card console-setup", novalidate: true },
    h("h2", {}, "New session"),
    els.mode,
    h("p", {}, h("label", { for: "cs-participant" }, "Participant "), els.participant,
      h("datalist", { id: "cs-participants" }, participants.map((p) => h("option", { value: p.code })))),
    h("p", {}, h("label", { for: "cs-model" }, "Model "), els.model),
    els.skills,
    h("p", {}, h("label", {}, els.simulated, " Simulated participant (try the console alone: the simulator's child answers the robot)")),
    h("p", {}, h("label", { for: "cs-window" }, "Response window (s) "), els.window, " ",
      h("label", { for: "cs-auto" }, "Auto-accept certain suggestions after (s) "), els.auto,
      h("span", { class: "muted" }, " off by default (SPARC's supervised autonomy)")),
    h("p", {}, els.start),
    els.error);
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    els.error.textContent = "";
    const mode = form.querySelector("input[name=mode]:checked").value;
    const body = { mode, participant: els.participant.value.trim() };
    if (!/^[A-Za-z0-9_.-]+$/.test(body.participant)) {
      els.error.textContent = "Enter the participant's code (letters, digits, _ . -).";
      els.participant.focus();
      return;
    }
    if (mode === "assist") {
      body.model_id = Number(els.model.value) || null;
      body.skills = [...els.skills.querySelectorAll("input:checked")].map((i) => Number(i.value));
      if (els.simulated.checked) body.simulated_participant = { seed: Math.floor(Math.random() * 1000) };
    }
    if (els.window.value) body.response_window_s = Number(els.window.value);
    if (els.auto.value) body.auto_accept_s = Number(els.auto.value);
    els.start.disabled = true;
    els.start.textContent = "Starting… (loading the model)";
    try {
      const live = await api("/api/v1/live", { method: "POST", body });
      history.pushState(null, "", `/console?live=${live.id}`);
      runLive(root, live);
    } catch (e) {
      els.error.textContent = `Could not start: ${e.message}`;
      els.start.disabled = false;
      els.start.textContent = "Start session";
    }
  });
  const list = running.length
    ? h("ul", { class: "running" }, running.map((r) => h("li", {},
        h("a", { href: `/console?live=${r.id}` }, `Session ${r.id}`),
        ` · ${r.mode} · ${r.participant} · held by ${r.controller} · ${r.trials} trials done`)))
    : h("p", { class: "muted" }, "No session is running.");
  clear(root, h("h1", {}, "Console"), form,
    h("section", { class: "card" }, h("h2", {}, "Running sessions"), list));
  await loadSkills().catch((e) => { els.error.textContent = e.message; });
  els.participant.focus();
}

// --------------------------------------------------------------------------- live

function runLive(root, live) {
  const ui = buildLive(root, live);
  let session = live;
  let state = live.state;
  let clockOffset = live.clock_s - performance.now() / 1000; // session clock = now + offset
  let socket = null;
  const skeleton = new SkeletonView(ui.canvas, { label: "Participant (live, mirrored)" });
  const wizardView = new SkeletonView(ui.wizardCanvas, { label: "Wizard (the robot imitates)", color: "#b35900" });
  ui.wizardCanvas.hidden = live.mode !== "record";
  wizardView.draw();
  const evidenceView = new SkeletonView(ui.evidenceCanvas, { label: "Evidence replay" });
  skeleton.draw();
  evidenceView.draw("press Replay on a neighbor");
  const bundles = new Map();
  let searchMode = null; // null | {correct: decisionId}
  let endArmed = 0;

  const say = (text, kind = "") => {
    ui.msg.textContent = text;
    ui.msg.className = `console-msg ${kind}`;
  };
  const clock = () => performance.now() / 1000 + clockOffset;

  const send = async (command, okText) => {
    try {
      const result = await socket.command(command);
      if (okText) say(okText, "ok");
      return result;
    } catch (e) {
      say(e.message, "bad");
      return null;
    }
  };

  // ---- commands
  const accept = () => {
    if (!state.pending) return say("No suggestion is pending.", "bad");
    const p = state.pending;
    send({ kind: "accept", suggestion_id: p.suggestion_id }, `Accepted: ${p.behavior_name}`);
  };
  const choose = (behavior, how, name) => {
    if (state.pending) {
      return send({ kind: "choose", suggestion_id: state.pending.suggestion_id, behavior, how }, `Overridden: ${name}`);
    }
    if (behavior === "End") return say("End is chosen from a suggestion.", "bad");
    return send({ kind: "perform", behavior }, `Performing ${name}`);
  };
  const emergencyStop = async () => {
    say("EMERGENCY STOP sent", "bad");
    if (socket.open) {
      send({ kind: "stop" }, "Emergency stop: the robot halted. Resume (R) or end the session.");
    } else {
      // the console's socket is down: stop the robot and the session over REST
      await Promise.allSettled([
        api("/api/v1/robot/stop", { method: "POST" }),
        api(`/api/v1/live/${session.id}/commands`, { method: "POST", body: { command_id: `stop-${Date.now()}`, command: { kind: "stop" } } }),
      ]);
    }
  };
  const end = () => {
    if (Date.now() - endArmed > 3000) {
      endArmed = Date.now();
      ui.end.textContent = "Press again to end";
      setTimeout(() => { ui.end.textContent = "End session"; }, 3000);
      return;
    }
    send({ kind: "end" }).then((r) => {
      if (r) {
        socket.close();
        showEnded(root, { ...session, session_id: r.session_id, status: "ended" });
      }
    });
  };

  // ---- rendering
  const renderAll = () => {
    renderBar(ui, session, state, socket);
    renderTrial(ui, session, state);
    renderSuggestion(ui, session, state, { accept, choose });
    renderEvidence(ui, state, replay);
    renderDecisions(ui, state, startCorrect);
    renderSearch();
  };

  const replay = async (n, which) => {
    try {
      if (!bundles.has(n.session_id)) {
        say(`Loading session ${n.session_id}…`);
        bundles.set(n.session_id, await api(`/api/v1/sessions/${encodeURIComponent(n.session_id)}/bundle`));
        say("");
      }
      const doc = bundles.get(n.session_id);
      const stream = which === "child" ? doc.child_joints : doc.robot_joints;
      const from = which === "child" ? n.start_s : n.end_s;
      const to = which === "child" ? n.end_s : n.end_s + 4;
      const i0 = Math.max(0, Math.ceil((from - stream.t0) * stream.rate_hz));
      const i1 = Math.max(i0, Math.ceil((to - stream.t0) * stream.rate_hz));
      evidenceView.label = which === "child" ? `Participant then (${n.session_id}, trial ${n.trial_index})` : `Wizard then: ${n.behavior_name}`;
      evidenceView.replay(stream.frames.slice(i0, i1), stream.rate_hz, `${from.toFixed(1)}–${to.toFixed(1)} s`);
    } catch (e) {
      say(`Replay: ${e.message}`, "bad");
    }
  };

  // ---- search box: any behavior of the trial's skill (or correcting a decision)
  const behaviorsOfSkill = (skillId) => {
    const skill = (session.model?.skills || []).find((s) => s.id === skillId);
    return skill ? skill.behaviors : [];
  };
  const renderSearch = () => {
    const dec = searchMode?.correct ? state.decisions.find((d) => d.id === searchMode.correct) : null;
    const skillId = dec ? dec.skill : state.trial?.skill;
    const q = ui.search.value.trim().toLowerCase();
    const items = behaviorsOfSkill(skillId).filter((b) => !q || b.name.toLowerCase().includes(q) || String(b.id) === q);
    ui.searchLabel.textContent = dec ? `Correct decision ${dec.id} (was ${dec.behavior_name}) to:` : "Pick any behavior (/)";
    clear(ui.results, items.slice(0, 12).map((b, i) => h("li", {
      role: "option", id: `cs-opt-${i}`, "aria-selected": i === ui.cursor ? "true" : "false",
      dataset: { behavior: b.id, name: b.name },
      onmousedown: (ev) => { ev.preventDefault(); pickSearch(b); },
    }, b.name)));
    ui.results.hidden = document.activeElement !== ui.search;
  };
  const pickSearch = (b) => {
    const behavior = b.id === "End" ? "End" : Number(b.id);
    if (searchMode?.correct) {
      send({ kind: "correct", decision_id: searchMode.correct, behavior }, `Decision ${searchMode.correct} corrected to ${b.name}`);
    } else {
      choose(behavior, "search", b.name);
    }
    searchMode = null;
    ui.search.value = "";
    ui.search.blur();
    ui.card.focus();
  };
  const startCorrect = (decisionId) => {
    searchMode = { correct: decisionId };
    ui.cursor = 0;
    ui.search.focus();
    renderSearch();
  };
  ui.search.addEventListener("input", () => { ui.cursor = 0; renderSearch(); });
  ui.search.addEventListener("focus", () => { ui.cursor = 0; renderSearch(); });
  ui.search.addEventListener("blur", () => { ui.results.hidden = true; });
  ui.search.addEventListener("keydown", (ev) => {
    const opts = [...ui.results.querySelectorAll("li")];
    if (ev.key === "ArrowDown" || ev.key === "ArrowUp") {
      ev.preventDefault();
      ui.cursor = Math.max(0, Math.min(opts.length - 1, ui.cursor + (ev.key === "ArrowDown" ? 1 : -1)));
      renderSearch();
    } else if (ev.key === "Enter") {
      ev.preventDefault();
      const o = opts[ui.cursor];
      if (o) pickSearch({ id: o.dataset.behavior, name: o.dataset.name });
    } else if (ev.key === "Escape" && searchMode) {
      ev.stopPropagation();
      searchMode = null;
      ui.search.blur();
    }
  });

  // ---- buttons
  ui.stop.addEventListener("click", emergencyStop);
  ui.resume.addEventListener("click", () => send({ kind: "resume" }, "Resumed"));
  ui.end.addEventListener("click", end);
  ui.newTrial.addEventListener("click", () => newTrial());
  const newTrial = () => {
    const skill = ui.nextSkill.value === "" ? null : Number(ui.nextSkill.value);
    send({ kind: "new_trial", skill }, "New trial");
  };
  ui.prompts.forEach((b, i) => b.addEventListener("click", () => send({ kind: "prompt_level", level: i + 1 }, `Prompt level ${i + 1} logged`)));
  ui.rewards.forEach((b, i) => b.addEventListener("click", () => send({ kind: "reward", reward: REWARDS[i][0] }, `Reward: ${REWARDS[i][0]}`)));
  ui.auto.addEventListener("change", () => {
    const s = ui.auto.checked ? Number(ui.autoS.value) || 3 : null;
    send({ kind: "options", auto_accept_s: s }, s ? `Auto-accept of certain suggestions after ${s} s` : "Auto-accept off");
  });

  // ---- keyboard: the whole session runs from the keyboard
  document.onkeydown = (ev) => {
    if (!root.contains(ui.page)) { document.onkeydown = null; return; }
    if (ev.key === "Escape") { ev.preventDefault(); emergencyStop(); return; }
    const t = ev.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) return;
    if (ev.ctrlKey || ev.metaKey) return;
    if (ev.altKey && /^Digit[1-4]$/.test(ev.code)) {
      ev.preventDefault();
      ui.prompts[Number(ev.code.slice(5)) - 1].click();
      return;
    }
    if ((ev.key === "Enter" || ev.key === " ") && !(t && t.tagName === "BUTTON" && t !== ui.acceptBtn)) {
      ev.preventDefault();
      accept();
      return;
    }
    if (/^[1-9]$/.test(ev.key) && state.pending) {
      const alt = state.pending.alternatives.find((a) => a.rank === Number(ev.key));
      if (alt) choose(alt.behavior, "alternative", alt.behavior_name);
      else say(`No alternative ${ev.key}.`, "bad");
      ev.preventDefault();
      return;
    }
    const k = ev.key.toLowerCase();
    if (k === "/") { ev.preventDefault(); searchMode = null; ui.search.focus(); }
    else if (k === "n") { ev.preventDefault(); newTrial(); }
    else if (k === "r") { ev.preventDefault(); send({ kind: "resume" }, "Resumed"); }
    else if (k === "c") {
      const last = [...state.decisions].reverse().find((d) => !d.superseded_by);
      if (last) { ev.preventDefault(); startCorrect(last.id); }
    } else {
      const r = REWARDS.findIndex(([, key]) => key.toLowerCase() === k);
      if (r >= 0) { ev.preventDefault(); ui.rewards[r].click(); }
    }
  };

  // ---- the socket
  const onMessage = (msg) => {
    if (msg.type === "state") {
      const hadPending = state.pending?.suggestion_id;
      session = msg.session;
      state = msg.state;
      clockOffset = session.clock_s - performance.now() / 1000;
      renderAll();
      if (state.pending && state.pending.suggestion_id !== hadPending && !ui.page.contains(document.activeElement)) ui.card.focus();
      if (state.pending && state.pending.suggestion_id !== hadPending && document.activeElement === document.body) ui.card.focus();
      if (session.status === "ended") {
        socket.close();
        showEnded(root, session);
      }
    } else if (msg.type === "frames" && msg.source === "participant") {
      skeleton.push(msg.frames);
    } else if (msg.type === "frames" && msg.source === "wizard") {
      wizardView.push(msg.frames);
    } else if (msg.type === "phrase") {
      const li = h("li", { class: msg.source }, h("span", { class: "who" }, msg.source === "participant" ? "Participant" : "Wizard"), ` ${quoted(msg.phrase.text)} `,
        h("span", { class: "muted" }, `${msg.phrase.start.toFixed(1)} s`));
      ui.phrases.prepend(li);
      while (ui.phrases.children.length > 30) ui.phrases.lastChild.remove();
    } else if (msg.type === "error") {
      say(msg.detail, "bad");
    }
  };
  const onStatus = (status, detail) => {
    ui.conn.textContent = { open: "● live", connecting: "connecting…", reconnecting: "reconnecting… (nothing is lost)", refused: "not connected" }[status];
    ui.conn.className = `conn ${status}`;
    if (status === "refused") {
      clear(ui.notice, h("strong", {}, detail || "This session is held by another wizard."), " ",
        h("button", { type: "button", id: "cs-takeover", onclick: () => {
          socket = new LiveSocket(session.id, { onMessage, onStatus, takeover: true });
          window.tlfdConsole.socket = socket;
          ui.notice.hidden = true;
        } }, "Take over"));
      ui.notice.hidden = false;
    }
  };
  socket = new LiveSocket(live.id, { onMessage, onStatus });
  window.tlfdConsole = { socket, get state() { return state; } }; // for the browser test and bench

  // ---- countdowns run locally from the pushed deadline (no polling)
  const tick = () => {
    if (!root.contains(ui.page)) return;
    renderClock(ui, session, state, clock());
    requestAnimationFrame(tick);
  };
  renderAll();
  requestAnimationFrame(tick);
  ui.card.focus();
}

function buildLive(root, live) {
  const btn = (label, attrs = {}) => h("button", { type: "button", ...attrs }, label);
  const ui = {
    title: h("span", { class: "title" }),
    conn: h("span", { class: "conn" }, "connecting…"),
    robot: h("span", { class: "robot-badge" }),
    score: h("span", { class: "score", id: "cs-score", "aria-live": "polite" }),
    stop: btn("■ STOP (Esc)", { class: "stop", id: "cs-stop", "aria-keyshortcuts": "Escape" }),
    resume: btn("Resume (R)", { id: "cs-resume", "aria-keyshortcuts": "R" }),
    end: btn("End session", { id: "cs-end" }),
    auto: h("input", { type: "checkbox", id: "cs-auto-on" }),
    autoS: h("input", { type: "number", id: "cs-auto-s", min: 0.5, max: 60, step: 0.5, value: 3 }),
    robotBanner: h("div", { class: "banner robot-banner", id: "cs-robot-banner", role: "alert", hidden: true }),
    notice: h("div", { class: "banner notice", id: "cs-notice", role: "status", hidden: true }),
    msg: h("div", { class: "console-msg", id: "cs-msg", role: "status", "aria-live": "polite" }),
    trial: h("div", { class: "trial", id: "cs-trial" }),
    countdown: h("div", { class: "countdown", id: "cs-countdown", "aria-live": "off" }),
    bar: h("div", { class: "bar" }, h("span", {})),
    newTrial: btn("New trial (N)", { id: "cs-new-trial", "aria-keyshortcuts": "N" }),
    nextSkill: h("select", { id: "cs-next-skill", "aria-label": "Next trial's skill" }),
    prompts: [1, 2, 3, 4].map((n) => btn(`Prompt ${n}`, { class: "prompt", "aria-keyshortcuts": `Alt+${n}`, title: `Alt+${n}` })),
    rewards: REWARDS.map(([r, k]) => btn(`${r[0].toUpperCase()}${r.slice(1)} (${k})`, { class: "reward", "aria-keyshortcuts": k })),
    card: h("section", { class: "suggestion", id: "cs-suggestion", tabindex: "-1", "aria-label": "Suggestion", "aria-live": "polite" }),
    acceptBtn: null,
    alternatives: h("ol", { class: "alternatives", id: "cs-alternatives" }),
    searchLabel: h("label", { for: "cs-search" }, "Pick any behavior (/)"),
    search: h("input", { id: "cs-search", type: "search", autocomplete: "off", role: "combobox", "aria-controls": "cs-results", "aria-expanded": "false", placeholder: "type to search the skill's behaviors" }),
    results: h("ul", { id: "cs-results", role: "listbox", hidden: true }),
    cursor: 0,
    evidence: h("ol", { class: "neighbors", id: "cs-evidence" }),
    evidenceCanvas: h("canvas", { width: 340, height: 150, class: "replay" }),
    canvas: h("canvas", { width: 300, height: 170, id: "cs-skeleton" }),
    wizardCanvas: h("canvas", { width: 300, height: 170, id: "cs-wizard-skeleton" }),
    phrases: h("ul", { class: "phrases", id: "cs-phrases" }),
    decisions: h("tbody", {}),
  };
  ui.page = h("div", { class: "console" },
    h("div", { class: "console-bar", role: "toolbar", "aria-label": "Session" },
      ui.stop, ui.title, ui.conn, ui.robot, ui.score,
      h("label", { class: "auto", title: "SPARC's supervised autonomy: certain suggestions are accepted unless you act" }, ui.auto, " auto-accept ", ui.autoS, " s"),
      ui.resume, ui.end),
    ui.robotBanner, ui.notice, ui.msg,
    h("div", { class: "console-grid" },
      h("section", { class: "card trial-panel", "aria-label": "Trial" },
        h("h2", {}, "Trial"), ui.trial, ui.countdown, ui.bar,
        h("div", { class: "controls" }, ui.newTrial, ui.nextSkill),
        h("div", { class: "controls", role: "group", "aria-label": "Prompt level" }, ui.prompts),
        h("div", { class: "controls", role: "group", "aria-label": "Manding rewards" }, ui.rewards),
        h("h3", {}, "Participant"), ui.canvas, ui.wizardCanvas, ui.phrases),
      h("div", { class: "center" },
        ui.card,
        h("section", { class: "card" }, h("h3", {}, "Alternatives in this skill (number keys)"), ui.alternatives,
          h("div", { class: "search" }, ui.searchLabel, ui.search, ui.results))),
      h("section", { class: "card evidence-panel", "aria-label": "Evidence" },
        h("h2", {}, "Why: the nearest demonstrations"), ui.evidence, ui.evidenceCanvas)),
    h("section", { class: "card decisions" },
      h("h2", {}, "Decisions (C corrects the last one)"),
      h("table", {}, h("thead", {}, h("tr", {}, ["#", "trial", "suggested", "performed", "certainty", "how", ""].map((c) => h("th", {}, c)))), ui.decisions)),
    h("p", { class: "keys muted" },
      "Keys: Enter/space accept · 1–9 alternative · / search · N new trial · Alt+1–4 prompt level · G V S rewards · C correct last decision · Esc emergency stop · R resume"));
  clear(root, ui.page);
  return ui;
}

function renderBar(ui, session, state, socket) {
  ui.title.textContent = `Session ${session.id} · ${session.mode === "assist" ? "Assist" : "Record"} · ${session.participant}`;
  const r = state.robot || {};
  ui.robot.textContent = r.connected ? "robot ● on" : "robot ○ off";
  ui.robot.className = `robot-badge ${r.connected ? "ok" : "bad"}`;
  const robotErr = !r.connected ? r.detail : state.last_action && state.last_action.robot_error;
  ui.robotBanner.hidden = !robotErr;
  clear(ui.robotBanner, robotErr
    ? [h("strong", {}, "Robot not connected"), " — is the robot bridge running? (tlfd bridge; tlfd demo starts one). The session goes on recording and every decision is kept. ",
       h("span", { class: "muted" }, robotErr.replace(/^robot not connected:?\s*/, ""))]
    : []);
  const s = state.score || {};
  clear(ui.score,
    h("span", { class: "acc" }, `✔ ${s.accepted || 0} accepted`), " ", h("span", { class: "ovr" }, `✎ ${s.overridden || 0} overridden`),
    h("span", { class: "muted" }, ` · ${s.certain || 0} certain · ${s.uncertain || 0} uncertain` + (s.auto ? ` · ${s.auto} auto` : "") + (s.corrected ? ` · ${s.corrected} corrected` : "")));
  const stopped = session.status === "stopped";
  ui.page.classList.toggle("stopped", stopped);
  ui.resume.disabled = !stopped;
  ui.resume.hidden = !stopped; // shown when there is something to resume
  ui.stop.disabled = stopped;
  ui.auto.checked = !!session.options?.auto_accept_s;
  if (session.options?.auto_accept_s) ui.autoS.value = session.options.auto_accept_s;
  ui.auto.disabled = session.mode !== "assist";
  const notice = state.notice;
  if (notice && !document.getElementById("cs-takeover")) {
    ui.notice.textContent = notice;
    ui.notice.hidden = false;
  } else if (!notice && !document.getElementById("cs-takeover")) {
    ui.notice.hidden = true;
  }
  void socket;
}

function renderTrial(ui, session, state) {
  const t = state.trial;
  const skills = session.model?.skills || [];
  if (ui.nextSkill.options.length !== skills.length + 1) {
    const today = session.skills?.length ? skills.filter((s) => session.skills.includes(s.id)) : skills;
    clear(ui.nextSkill, h("option", { value: "" }, session.mode === "assist" ? "skill: console picks" : "skill: not set"),
      today.map((s) => h("option", { value: s.id }, s.name)));
  }
  ui.nextSkill.hidden = session.mode !== "assist";
  if (!t) {
    clear(ui.trial, h("p", { class: "idle" }, state.phase === "ended" ? "Session ended." : `No trial running. Press N for a new trial${session.mode === "assist" ? " (the robot delivers its S^D)" : ""}.`),
      h("p", { class: "muted" }, `${(state.trials || []).length} trials done`));
    return;
  }
  clear(ui.trial,
    h("p", { class: "skill" }, h("span", { class: "muted" }, `Trial ${t.index + 1} · skill `), h("strong", {}, t.skill_name || "(not set)")),
    h("ol", { class: "history", "aria-label": "Behaviors so far" }, (t.history_names || []).map((n, i) => h("li", { class: i === 0 ? "sd" : "" }, i === 0 ? `S^D: ${n}` : n))),
    t.prompt_levels.length || t.rewards.length
      ? h("p", { class: "muted" }, [t.prompt_levels.length ? `prompts ${t.prompt_levels.join(", ")}` : "", t.rewards.length ? ` rewards ${t.rewards.join(", ")}` : ""].join(" "))
      : null);
}

function renderClock(ui, session, state, now) {
  const fill = ui.bar.firstChild;
  if (session.status === "stopped") {
    ui.countdown.textContent = "Paused: emergency stop. Resume (R) or end the session.";
    fill.style.width = "0%";
    return;
  }
  if (state.phase === "waiting" && state.deadline_t !== null) {
    const left = Math.max(0, state.deadline_t - now);
    const acting = state.last_action && now < state.last_action.t_end;
    let text = acting ? `Robot performing ${state.last_action.behavior_name}… ` : "";
    if (state.pending) text += `Participant responding… the suggestion updates as they respond; final ~1 s after they stop (at the latest in ${left.toFixed(1)} s)`;
    else if (state.response) text += `Participant responding… the suggestion comes ~1 s after they stop (at the latest in ${left.toFixed(1)} s)`;
    else text += `Response window: next suggestion when the participant responds, at the latest in ${left.toFixed(1)} s`;
    ui.countdown.textContent = text;
    fill.style.width = `${Math.min(100, (100 * left) / (session.response_window_s + 3))}%`;
  } else if (state.phase === "deciding" && state.pending) {
    const auto = session.options?.auto_accept_s;
    if (auto && state.pending.certain) {
      const left = Math.max(0, (state.final_at ?? state.pending_at) + auto - now); // from when it became final
      ui.countdown.textContent = `Auto-accept in ${left.toFixed(1)} s (certain suggestion) — any key to decide yourself`;
      fill.style.width = `${(100 * left) / auto}%`;
    } else {
      ui.countdown.textContent = "Your decision: Enter to accept, a number for an alternative";
      fill.style.width = "0%";
    }
  } else if (state.phase === "performing") {
    ui.countdown.textContent = "Sending to the robot…";
  } else {
    ui.countdown.textContent = "";
    fill.style.width = "0%";
  }
}

function renderSuggestion(ui, session, state, { accept, choose }) {
  const p = state.pending;
  if (session.mode !== "assist") {
    clear(ui.card, h("p", { class: "big muted" }, "Record mode: you teleoperate; the tracker and the speech recogniser stream in; your toggles are logged."));
    ui.card.className = "suggestion none";
    clear(ui.alternatives);
    return;
  }
  if (!p) {
    ui.card.className = "suggestion none";
    clear(ui.card, h("p", { class: "big muted" }, state.phase === "waiting" ? "Waiting for the participant…" : "No suggestion pending"));
    clear(ui.alternatives);
    return;
  }
  const certain = p.certain;
  // Provisional: the participant is still responding and the next phrase may replace it.
  const final = !!state.pending_final;
  const changed = ui.shownId !== undefined && ui.shownId !== p.suggestion_id;
  ui.shownId = p.suggestion_id;
  ui.card.className = `suggestion ${certain ? "certain" : "uncertain"} ${final ? "final" : "provisional"}${changed ? " updated" : ""}`;
  ui.card.dataset.suggestion = p.suggestion_id;
  ui.acceptBtn = h("button", { type: "button", class: "primary accept", id: "cs-accept", onclick: accept }, "Accept (Enter)");
  const d = p.distance;
  const thr = p.threshold;
  clear(ui.card,
    h("div", { class: `finality ${final ? "final" : "provisional"}`, id: "cs-finality" },
      final ? "■ FINAL — the participant's response is over" : "⟳ PROVISIONAL — updating as the participant responds"),
    h("div", { class: "certainty", id: "cs-certainty" }, certain ? "✔ CERTAIN" : "⚠ UNCERTAIN — check the evidence"),
    h("p", { class: "next-label muted" }, `Next for ${p.skill_name}:`),
    h("p", { class: "behavior", id: "cs-behavior" }, p.behavior_name),
    h("p", { class: "why" },
      `distance ${d === null ? "–" : d.toFixed(3)} ${d !== null && thr !== null && d <= thr ? "≤" : ">"} threshold ${thr === null ? "–" : thr.toFixed(3)} · ${MATCH[p.history_match] || p.history_match}`),
    h("div", { class: "dist", title: "the nearest state's distance against the certainty threshold" },
      h("span", { style: `width:${Math.min(100, (100 * (d ?? 0)) / Math.max(1e-9, 2 * (thr || 1)))}%` }),
      h("i", { style: "left:50%" })),
    responseReading(p.response),
    ui.acceptBtn);
  clear(ui.alternatives, p.alternatives.map((a) => h("li", {},
    h("button", { type: "button", class: "alt", dataset: { rank: a.rank }, onclick: () => choose(a.behavior, "alternative", a.behavior_name) },
      h("kbd", {}, String(a.rank)), ` ${a.behavior_name}`),
    h("span", { class: "muted" }, a.distance === null ? " no example" : ` d=${a.distance.toFixed(3)}${a.neighbor ? ` · ${quoted(a.neighbor.phrases.join(" / "))}` : ""}`))));
}

function renderEvidence(ui, state, replay) {
  const p = state.pending;
  if (!p) {
    clear(ui.evidence, h("li", { class: "muted" }, "The neighbors behind the next suggestion appear here."));
    return;
  }
  clear(ui.evidence, p.neighbors.map((n, i) => {
    const js = n.joint_summary || {};
    const moved = js.max_hand_travel_m !== undefined ? `hands moved ${(js.max_hand_travel_m * 100).toFixed(0)} cm` : "no tracking";
    return h("li", { class: `neighbor ${n.behavior === p.behavior ? "agrees" : "differs"}` },
      h("div", { class: "who" }, `#${i + 1} · ${n.session_id || n.source}, trial ${n.trial_index ?? "–"} · ${seconds(n.start_s)}–${seconds(n.end_s)} · d=${n.distance === null ? "–" : n.distance.toFixed(3)} · ${MATCH[n.history_match] || ""}`),
      h("div", {}, h("b", {}, "Participant did: "), n.phrases.length ? n.phrases.map(quoted).join(" ") : "said nothing", ` · ${moved}`),
      h("div", {}, h("b", {}, "Wizard then: "), h("span", { class: "then" }, n.behavior_name)),
      n.session_id
        ? h("div", { class: "replay-buttons" },
            h("button", { type: "button", onclick: () => replay(n, "child") }, "Replay participant"),
            h("button", { type: "button", onclick: () => replay(n, "robot") }, "Replay wizard"))
        : null);
  }));
}

function renderDecisions(ui, state, startCorrect) {
  const rows = [...(state.decisions || [])].reverse().slice(0, 8);
  clear(ui.decisions, rows.map((d) => h("tr", { class: d.superseded_by ? "superseded" : "" },
    h("td", {}, String(d.id)),
    h("td", {}, d.trial === null ? "–" : String(d.trial + 1)),
    h("td", {}, d.suggested_name),
    h("td", {}, d.behavior_name),
    h("td", {}, d.certain ? "certain" : "uncertain"),
    h("td", {}, (d.supersedes ? `corrects ${d.supersedes}` : d.accepted ? `accepted${d.how === "auto" ? " (auto)" : ""}` : `overridden (${d.how})`) + (d.final === false ? " · while provisional" : "")),
    h("td", {}, d.superseded_by ? `corrected by ${d.superseded_by}` : h("button", { type: "button", class: "correct", onclick: () => startCorrect(d.id) }, "Correct")))));
}

// --------------------------------------------------------------------------- after the session

let endedShown = null;

async function showEnded(root, live) {
  document.onkeydown = null;
  if (endedShown === live.id) return; // the end command's answer and the last push both say so
  endedShown = live.id;
  if (!live.session_id) live = await api(`/api/v1/live/${live.id}`).catch(() => live);
  const sheetBox = h("div", {}, h("p", { class: "muted" }, "Loading the data sheet…"));
  clear(root,
    h("h1", {}, `Session ${live.id} ended`),
    h("section", { class: "card" },
      h("p", {}, "Recorded as demonstration ", h("a", { href: `/api/v1/sessions/${encodeURIComponent(live.session_id || "")}/bundle`, id: "cs-bundle" }, live.session_id || "(not stored)"),
        " — what you accepted and corrected is training data for the next model."),
      h("p", {}, h("a", { href: "/console", class: "button" }, "Start another session"))),
    h("section", { class: "card datasheet", id: "cs-datasheet" }, h("h2", {}, `Data sheet · ${live.participant}`), sheetBox));
  try {
    const sheet = await api(`/api/v1/participants/${encodeURIComponent(live.participant)}/datasheet`);
    clear(sheetBox,
      h("table", {}, h("thead", {}, h("tr", {}, ["skill", "trials", "correct at first try", "prompted", "error corrections", "trend (first-try share per session)"].map((c) => h("th", {}, c)))),
        h("tbody", {}, sheet.skills.map((s) => h("tr", {},
          h("td", {}, s.skill), h("td", {}, String(s.trials)), h("td", {}, String(s.correct_first_try)),
          h("td", {}, String(s.prompted)), h("td", {}, String(s.error_corrections)),
          h("td", { class: "trend" }, (sheet.trend[s.skill] || []).map((x) => (x === null ? "·" : `${Math.round(x * 100)}%`)).join(" → ")))))),
      h("p", {}, h("a", { href: `/api/v1/participants/${encodeURIComponent(live.participant)}/datasheet?format=csv`, download: `datasheet-${live.participant}.csv`, id: "cs-csv" }, "Export CSV"),
        h("span", { class: "muted" }, ` · ${sheet.sessions.length} sessions`)),
      h("details", {}, h("summary", {}, "How the sheet is derived"), h("pre", {}, sheet.derivation)));
  } catch (e) {
    clear(sheetBox, h("p", { class: "error" }, e.message));
  }
}
