// Repair page (/repair?model=ID): a therapist reads the learned model as skills -> behaviors
// -> actions and corrects it (paper §IV-D). Every change is an operation on a server-side
// draft (so a reload keeps it); saving makes a new model version.
import { repairApi } from "../repair/client.js";
import { renderDetail } from "../repair/detail.js";
import { h, pct, quoted } from "../dom.js";
import { markSelected } from "../repair/map.js";
import { pick } from "../repair/picker.js";
import { PAGE, renderTree } from "../repair/tree.js";

const t0 = performance.now();

function linkStyles() {
  if (!document.querySelector('link[href="/static/repair.css"]')) {
    document.head.append(h("link", { rel: "stylesheet", href: "/static/repair.css" }));
  }
}

function layout() {
  const button = (label, focus, attrs = {}) => h("button", { type: "button", dataset: { focus }, ...attrs }, label);
  const els = {
    model: h("select", { id: "repair-model", "aria-label": "Model version" }),
    undo: button("Undo", "undo", { disabled: true, "aria-keyshortcuts": "Control+Z" }),
    redo: button("Redo", "redo", { disabled: true, "aria-keyshortcuts": "Control+Shift+Z" }),
    changes: h("p", { class: "changes", id: "repair-changes" }),
    measure: button("Measure accuracy", "measure"),
    impact: h("p", { class: "impact", id: "repair-impact" }),
    save: button("Save as new version", "save", { class: "primary", disabled: true }),
    use: button("Use in console", "use"),
    discard: button("Discard draft", "discard", { disabled: true }),
    msg: h("div", { class: "msg", id: "repair-msg", role: "status", "aria-live": "polite" }),
    stale: h("div", { class: "stale", hidden: true, role: "region", "aria-label": "Newer version" }),
    warnings: h("details", { class: "model-warnings", id: "model-warnings", hidden: true }),
    tree: h("div", { class: "tree", id: "repair-tree", role: "region", "aria-label": "Skills, behaviors and actions" }),
    detail: h("aside", { class: "detail", id: "repair-detail", "aria-label": "Selected action" }),
    audit: h("ol", { class: "audit-list" }),
    auditBox: h("details", { class: "audit", id: "repair-audit" }, h("summary", {}, "Audit trail: who changed this model, and when")),
    learnBox: h("details", { class: "learn", id: "repair-learn" },
      h("summary", {}, "Learn a new model from the stored sessions")),
    learnPreset: h("select", { id: "learn-preset" },
      h("option", { value: "default" }, "default (this project's method)"),
      h("option", { value: "paper" }, "paper (the method as published)")),
    learnSkills: h("input", { id: "learn-skills", type: "number", min: 1, max: 200, step: 1, placeholder: "from the data" }),
    learnName: h("input", { id: "learn-name", type: "text", maxlength: 200, placeholder: "optional" }),
    learnStart: h("button", { type: "button", id: "learn-start", class: "primary" }, "Learn"),
    learnProgress: h("progress", { id: "learn-progress", max: 1, value: 0, hidden: true }),
    learnStatus: h("span", { id: "learn-status", role: "status", "aria-live": "polite" }),
  };
  els.auditBox.append(els.audit);
  els.learnBox.append(
    h("p", { class: "muted" },
      "Segments every stored session, clusters the actions into behaviors and target skills, and stores the " +
        "result as a new model version (this one is kept). If you know how many target skills were taught, say " +
        "so: the count is then not guessed from the data."),
    h("div", { class: "learn-form" },
      h("label", { for: "learn-preset" }, "Method "), els.learnPreset,
      h("label", { for: "learn-skills" }, " Target skills taught "), els.learnSkills,
      h("label", { for: "learn-name" }, " Name "), els.learnName,
      els.learnStart),
    h("div", { class: "learn-run" }, els.learnProgress, " ", els.learnStatus),
  );
  const page = h(
    "div",
    { class: "repair" },
    h(
      "div",
      { class: "repair-bar", role: "toolbar", "aria-label": "Repair" },
      h("label", { for: "repair-model", class: "model-label" }, "Model"),
      els.model,
      els.undo,
      els.redo,
      els.save,
      els.use,
      els.discard,
    ),
    h("div", { class: "repair-status" }, els.changes, h("div", { class: "impact-box" }, els.measure, els.impact)),
    els.msg,
    els.stale,
    els.warnings,
    h("div", { class: "repair-main" }, els.tree, els.detail),
    els.auditBox,
    els.learnBox,
    h(
      "p",
      { class: "keys muted" },
      "Keyboard: Tab to an action card, Enter to open it, M to move it, N for a new behavior, H to hide or show, " +
        "Delete to delete, R to restore, X to select it for a split, ↑/↓ for the next card; Ctrl+Z undo, Ctrl+Shift+Z redo. " +
        "Or drag a card onto a behavior.",
    ),
  );
  return { page, els };
}

// The stored model's tree (GET /api/v1/models/{id}) in the shape of a draft view, read only.
function readOnlyView(tree) {
  const actions = [];
  const deleted = [];
  const skills = tree.skills.map((s) => ({
    ...s,
    behaviors: s.behaviors.map((b) => {
      const ids = [];
      for (const a of b.actions) {
        actions[a.id] = { ...a, skill: s.id, behavior: b.id, moved: false };
        (a.deleted ? deleted : ids).push(a.id);
      }
      return { ...b, n_hidden: b.actions.filter((a) => a.hidden && !a.deleted).length, actions: ids };
    }),
  }));
  for (const a of tree.pruned_actions) actions[a.id] = { ...a, skill: -1, behavior: -1, moved: false };
  return {
    draft: { revision: 0, applied: 0, n_ops: 0, can_undo: false, can_redo: false, stale: false },
    model: tree,
    changes: { operations: 0, moved: 0, hidden: 0, deleted: 0, merges: 0, splits: 0, renamed_behaviors: 0,
      renamed_skills: 0, restored: 0, skill_agreement: null, behavior_agreement: null },
    history: [],
    skills,
    actions,
    deleted_actions: deleted,
    pruned_actions: tree.pruned_actions.map((a) => a.id),
  };
}

// One request per key while it is wanted again; a failed one is forgotten, so a retry asks anew.
function cached(cache, key, load) {
  if (!cache.has(key)) {
    cache.set(key, load().catch((e) => {
      cache.delete(key);
      throw e;
    }));
  }
  return cache.get(key);
}

export async function render(root) {
  linkStyles();
  const { page, els } = layout();
  root.replaceChildren(page);
  const ui = { selected: null, collapsed: new Set(), shown: new Map(), checked: new Set(), maps: new Set() };
  let models = [];
  let modelId = null;
  let view = null;
  let busy = false;
  const joints = new Map();
  const maps = new Map(); // "model:skill:action ids" -> the layout's promise

  const say = (text, kind = "info") => {
    els.msg.className = `msg msg-${kind}`;
    els.msg.replaceChildren(text);
  };

  // ------------------------------------------------------------------ drawing
  function focusKey() {
    const el = document.activeElement;
    if (!el || !page.contains(el)) return null;
    if (el.dataset.action) return `action:${el.dataset.action}`;
    return el.dataset.focus ? `focus:${el.dataset.focus}` : null;
  }

  function restoreFocus(key, fallbackAction) {
    const find = (k) => {
      if (!k) return null;
      const [kind, v] = k.split(":");
      return kind === "action"
        ? els.tree.querySelector(`[data-action="${CSS.escape(v)}"]`)
        : page.querySelector(`[data-focus="${CSS.escape(v)}"]`);
    };
    const el = find(key) || (fallbackAction !== undefined ? find(`action:${fallbackAction}`) : null);
    if (el && !el.disabled) el.focus({ preventScroll: false });
  }

  function describeChanges(c) {
    const parts = [
      `${c.moved} moved`,
      `${c.hidden} hidden`,
      `${c.deleted} deleted`,
    ];
    if (c.merges) parts.push(`${c.merges} merged`);
    if (c.splits) parts.push(`${c.splits} split`);
    if (c.renamed_behaviors + c.renamed_skills) parts.push(`${c.renamed_behaviors + c.renamed_skills} renamed`);
    if (c.restored) parts.push(`${c.restored} restored`);
    const agree = c.behavior_agreement === null ? "" :
      ` · agreement with the learned clusters: skills ${pct(c.skill_agreement)}, behaviors ${pct(c.behavior_agreement)}`;
    return `This draft: ${parts.join(", ")} (${c.operations} operation${c.operations === 1 ? "" : "s"})${agree}`;
  }

  function draw({ focus, fallbackAction } = {}) {
    const key = focus === undefined ? focusKey() : focus;
    const d = view.draft;
    els.undo.disabled = !d.can_undo;
    els.redo.disabled = !d.can_redo;
    els.undo.textContent = "Undo";
    els.redo.textContent = "Redo";
    els.undo.title = d.undo_label ? `Undo: ${d.undo_label}` : "Nothing to undo";
    els.redo.title = d.redo_label ? `Redo: ${d.redo_label}` : "Nothing to redo";
    els.undo.setAttribute("aria-label", d.undo_label ? `Undo: ${d.undo_label}` : "Undo (nothing to undo)");
    els.redo.setAttribute("aria-label", d.redo_label ? `Redo: ${d.redo_label}` : "Redo (nothing to redo)");
    els.save.disabled = d.applied === 0 || ctl.readOnly;
    els.discard.disabled = d.n_ops === 0 || ctl.readOnly;
    els.measure.disabled = ctl.readOnly;
    const current = models.find((m) => m.id === modelId);
    els.use.disabled = Boolean(current && current.active) || ctl.readOnly;
    els.use.textContent = current && current.active ? "Used by the console ✓" : "Use in console";
    els.changes.textContent = describeChanges(view.changes);
    if (lastImpact && lastImpact.result) showImpact(lastImpact);
    drawStale();
    renderTree(els.tree, view, ctl);
    renderDetail(els.detail, view, ctl);
    restoreFocus(key, fallbackAction);
    if (els.auditBox.open) loadAudit();
  }

  function drawStale() {
    const d = view.draft;
    els.stale.hidden = !d.stale;
    if (!d.stale) return;
    const n = d.newer_version;
    const rebase = h("button", { type: "button", dataset: { focus: "rebase" } }, `Re-base my draft onto version ${n.version}`);
    rebase.addEventListener("click", () => act(() => repairApi.rebase(modelId, view.draft.revision), { after: rebased }));
    const open = h("button", { type: "button" }, `Open version ${n.version} instead`);
    open.addEventListener("click", () => switchModel(n.id));
    els.stale.replaceChildren(
      h("p", {}, `A newer version ${n.version} of this model was saved by ${n.created_by || "someone"} (${n.created_at.slice(0, 16).replace("T", " ")}). ` +
        "This draft cannot be saved on top of it as it is: re-base it (your changes are replayed onto the newer version) or discard it."),
      rebase,
      open,
    );
  }

  function rebased(v) {
    const skipped = v.skipped || [];
    switchModel(v.draft.base_version_id, { keepMessage: true });
    say(`Re-based onto the newer version: ${v.draft.n_ops} change(s) kept` +
      (skipped.length ? `, ${skipped.length} no longer applied (${skipped.map((s) => s.reason).join("; ")})` : "") + ".", "ok");
  }

  // ------------------------------------------------------------------ talking to the API
  async function refresh() {
    try {
      view = await repairApi.draft(modelId);
      draw();
    } catch {
      // keep the message of the error that led here
    }
  }

  async function act(call, { after, fallbackAction, done, focus } = {}) {
    if (busy) return;
    busy = true;
    const key = focus !== undefined ? focus : focusKey();
    try {
      const out = await call();
      if (after) await after(out);
      else {
        view = out;
        draw({ focus: key, fallbackAction });
        if (done) say(done(out), "ok");
      }
    } catch (e) {
      say(e.status === 409 || e.status === 404 || e.status === 422 ? e.message : `Could not do that: ${e.message}`, "error");
      await refresh();
    } finally {
      busy = false;
    }
  }

  const lastSummary = (v) => {
    const h = v.history.filter((x) => x.applied);
    return h.length ? `Done: ${h[h.length - 1].summary}.` : "Done.";
  };

  function op(o, opts = {}) {
    if (ctl.readOnly) return say("Read only: repairing a model is for therapists.", "error");
    return act(() => repairApi.op(modelId, view.draft.revision, o), { done: lastSummary, ...opts });
  }

  // the card to focus after an action leaves its list: the next one, else the previous
  function neighborOf(actionId) {
    const el = els.tree.querySelector(`[data-action="${actionId}"]`);
    const next = el && (el.nextElementSibling || el.previousElementSibling);
    return next ? Number(next.dataset.action) : actionId;
  }

  // focus after the action leaves its list: the card that followed it (else the action itself)
  function leaving(action) {
    const next = neighborOf(action);
    return { focus: `action:${next}`, fallbackAction: action };
  }

  function behaviorOptions(exclude) {
    const out = [];
    for (const s of view.skills) {
      for (const b of s.behaviors) {
        if (b.id === exclude) continue;
        out.push({ label: b.name, detail: `in ${quoted(s.name)} · ${b.n_actions} actions`, value: { behavior: b.id } });
      }
    }
    return out;
  }

  const ctl = {
    ui,
    readOnly: false,
    select(id) {
      // only the highlight and the panel change: no need to rebuild the tree
      ui.selected = id;
      for (const el of els.tree.querySelectorAll(".card.is-selected")) {
        el.classList.remove("is-selected");
        el.removeAttribute("aria-current");
      }
      const el = els.tree.querySelector(`[data-action="${id}"]`);
      if (el) {
        el.classList.add("is-selected");
        el.setAttribute("aria-current", "true");
      }
      markSelected(els.tree, id);
      renderDetail(els.detail, view, ctl);
    },
    toggleMap(id) {
      if (ui.maps.has(id)) ui.maps.delete(id);
      else ui.maps.add(id);
      draw({ focus: `focus:map-${id}` });
    },
    skillMap(skill) {
      // The layout depends only on which actions the skill holds: moves in or out redo it.
      const ids = skill.behaviors.flatMap((b) => b.actions).sort((a, b) => a - b);
      return cached(maps, `${modelId}:${skill.id}:${ids.join(",")}`, () => repairApi.skillMap(modelId, skill.id));
    },
    toggleChecked(id) {
      if (ui.checked.has(id)) ui.checked.delete(id);
      else ui.checked.add(id);
      draw({ focus: `action:${id}` });
    },
    toggleSkill(id) {
      if (ui.collapsed.has(id)) ui.collapsed.delete(id);
      else ui.collapsed.add(id);
      draw({ focus: `focus:toggle-${id}` });
    },
    showMore(key) {
      ui.shown.set(key, (ui.shown.get(key) || PAGE) + PAGE);
      draw();
    },
    reassign(action, behavior) {
      const a = view.actions[action];
      if (a && a.behavior === behavior && !a.deleted) return;
      return op({ type: "reassign", action, behavior }, leaving(action));
    },
    reassignNew(action, skill) {
      return op({ type: "reassign_new", action, skill }, leaving(action));
    },
    async move(action) {
      if (ctl.readOnly) return op(null);
      const a = view.actions[action];
      const options = behaviorOptions(a.behavior);
      for (const s of view.skills) {
        options.push({ label: `New behavior in ${quoted(s.name)}`, detail: "starts a behavior of its own", value: { skill: s.id } });
      }
      const choice = await pick(`Move action ${action} (${quoted(a.phrase)}) to…`, options);
      if (!choice) return restoreFocus(`action:${action}`);
      if (choice.behavior !== undefined) return ctl.reassign(action, choice.behavior);
      return ctl.reassignNew(action, choice.skill);
    },
    async newBehavior(action) {
      if (ctl.readOnly) return op(null);
      const a = view.actions[action];
      const choice = await pick(
        `Start a new behavior with action ${action} in…`,
        view.skills.map((s) => ({ label: s.name, detail: `${s.behaviors.length} behaviors`, value: s.id })),
      );
      if (choice === null) return restoreFocus(`action:${action}`);
      return ctl.reassignNew(a.id, choice);
    },
    hide(action, hidden) {
      return op({ type: "hide", action, hidden });
    },
    del(action) {
      return op({ type: "delete", action }, leaving(action));
    },
    restore(action) {
      return op({ type: "restore", action }, leaving(action));
    },
    rename(kind, id, name) {
      return op(kind === "skill" ? { type: "rename_skill", skill: id, name } : { type: "rename_behavior", behavior: id, name }, {
        fallbackAction: undefined,
      }).then(() => restoreFocus(`focus:rename-${kind}-${id}`));
    },
    async merge(behavior) {
      if (ctl.readOnly) return op(null);
      const into = view.skills.flatMap((s) => s.behaviors).find((b) => b.id === behavior);
      const choice = await pick(`Merge which behavior into ${quoted(into.name)}?`, behaviorOptions(behavior));
      if (!choice) return restoreFocus(`focus:merge-${behavior}`);
      return op({ type: "merge", behaviors: [behavior, choice.behavior] });
    },
    split(behavior, actions) {
      for (const a of actions) ui.checked.delete(a);
      return op({ type: "split", behavior, actions });
    },
    loadJoints(action) {
      return cached(joints, `${modelId}:${action}`, () => repairApi.action(modelId, action));
    },
    async replay(action) {
      try {
        await repairApi.perform(modelId, action);
        say(`Replaying action ${action} on the robot.`, "ok");
      } catch (e) {
        if (e.status === 404 || e.status === 503) {
          say("Robot view not running: start the simulated robot (python -m robot_bridge) to replay actions on it.", "error");
        } else say(`Could not replay on the robot: ${e.message}`, "error");
      }
    },
  };

  // ------------------------------------------------------------------ keyboard
  els.tree.addEventListener("keydown", (ev) => {
    const el = ev.target.closest && ev.target.closest("[data-action]");
    if (!el || ev.target !== el || ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const id = Number(el.dataset.action);
    const a = view.actions[id];
    const key = ev.key.length === 1 ? ev.key.toLowerCase() : ev.key;
    const cards = [...els.tree.querySelectorAll("[data-action]")];
    const handlers = {
      Enter: () => ctl.select(id),
      " ": () => ctl.select(id),
      m: () => !a.deleted && ctl.move(id),
      n: () => !a.deleted && ctl.newBehavior(id),
      h: () => !a.deleted && ctl.hide(id, !a.hidden),
      Delete: () => !a.deleted && ctl.del(id),
      Backspace: () => !a.deleted && ctl.del(id),
      r: () => a.deleted && ctl.restore(id),
      x: () => !a.deleted && ctl.toggleChecked(id),
      ArrowDown: () => cards[cards.indexOf(el) + 1]?.focus(),
      ArrowUp: () => cards[cards.indexOf(el) - 1]?.focus(),
    };
    if (handlers[key]) {
      ev.preventDefault();
      handlers[key]();
    }
  });
  document.addEventListener("keydown", (ev) => {
    if (!page.isConnected || !view) return;
    const typing = ev.target.closest && ev.target.closest("input, textarea, select, dialog");
    if (typing || !(ev.ctrlKey || ev.metaKey) || ev.key.toLowerCase() !== "z" && ev.key.toLowerCase() !== "y") return;
    ev.preventDefault();
    if (ev.shiftKey || ev.key.toLowerCase() === "y") els.redo.click();
    else els.undo.click();
  });

  // ------------------------------------------------------------------ the bar
  els.undo.addEventListener("click", () => {
    const label = view.draft.undo_label;
    if (view.draft.can_undo) act(() => repairApi.undo(modelId, view.draft.revision), { done: () => `Undone: ${label}.` });
  });
  els.redo.addEventListener("click", () => {
    const label = view.draft.redo_label;
    if (view.draft.can_redo) act(() => repairApi.redo(modelId, view.draft.revision), { done: () => `Redone: ${label}.` });
  });
  els.save.addEventListener("click", () => act(() => repairApi.save(modelId, view.draft.revision), {
    after: async (out) => {
      const v = out.version;
      await switchModel(v.id, { keepMessage: true });
      say(`Saved as version ${v.version} (model ${v.id}). The console still uses the version it used before: press “Use in console” to switch it.`, "ok");
      els.use.focus();
    },
  }));
  els.use.addEventListener("click", () => act(() => repairApi.activate(modelId), {
    after: async () => {
      models = await repairApi.models();
      fillModels();
      draw();
      say(`The console now uses version ${models.find((m) => m.id === modelId).version} (model ${modelId}).`, "ok");
    },
  }));
  els.discard.addEventListener("click", () => {
    if (!confirm("Discard every change of this draft? The stored model stays as it is.")) return;
    return act(() => repairApi.discard(modelId, view.draft.revision), {
      after: async () => {
        await switchModel(modelId, { keepMessage: true });
        say("Draft discarded: the model is as it was stored.", "ok");
      },
    });
  });
  els.model.addEventListener("change", () => switchModel(Number(els.model.value)));
  els.auditBox.addEventListener("toggle", () => els.auditBox.open && loadAudit());
  els.measure.addEventListener("click", measure);

  async function loadAudit() {
    try {
      const entries = await repairApi.audit(modelId, 100);
      els.audit.replaceChildren(
        ...entries.map((e) =>
          h("li", {}, h("time", { datetime: e.at }, e.at.slice(0, 19).replace("T", " ")), " ", h("strong", {}, e.actor), " ", e.summary,
            h("span", { class: "muted" }, ` (model ${e.model_id}, ${e.action})`)),
        ),
      );
      if (!entries.length) els.audit.append(h("li", { class: "muted" }, "Nothing recorded yet."));
    } catch (e) {
      els.audit.replaceChildren(h("li", {}, `Audit trail not available: ${e.message}`));
    }
  }

  let lastImpact = null;

  function showImpact(state) {
    lastImpact = state;
    const r = state.result;
    if (!r) {
      els.impact.textContent = state.status === "not_measured"
        ? "Policy accuracy before/after: not measured for this draft yet."
        : `Measuring… ${state.stage || ""} ${Math.round((state.progress || 0) * 100)}%`;
      return;
    }
    const c = r.clusters;
    const parts = [
      `Policy accuracy, each trial replayed with its ${r.held_out} held out, repaired clusters as truth: ` +
        `${pct(c.before.all.accuracy)} before → ${pct(c.after.all.accuracy)} after (${c.after.all.n} decisions)`,
    ];
    if (r.annotations) {
      parts.push(`against the annotations: ${pct(r.annotations.before.all.accuracy)} → ${pct(r.annotations.after.all.accuracy)}`);
    } else parts.push(r.annotations_note || "no annotations to score against");
    const stale = r.model_id !== modelId || r.revision !== view.draft.revision;
    els.impact.textContent = parts.join(" · ") + (stale ? " (measured before your latest changes: measure again)" : "");
  }

  async function measure() {
    els.measure.disabled = true;
    try {
      const job = await repairApi.measureImpact(modelId);
      els.impact.textContent = "Measuring… (replaying the stored demonstrations)";
      const result = await repairApi.untilDone(
        job.job_id,
        (j) => showImpact({ status: j.status, stage: j.stage, progress: j.progress }),
        "the measurement failed",
      );
      showImpact({ status: "succeeded", result });
    } catch (e) {
      els.impact.textContent = `Policy accuracy before/after not available: ${e.message}`;
    } finally {
      els.measure.disabled = false;
    }
  }

  // ------------------------------------------------------------------ loading a model
  function fillModels() {
    els.model.replaceChildren(
      ...models.map((m) =>
        h("option", { value: m.id, selected: m.id === modelId },
          `${m.name || "model"} · v${m.version} · ${m.kind}${m.active ? " · in use" : ""} (#${m.id})`),
      ),
    );
  }

  // What learning warned about this model (a trial it could not use, all trials one skill):
  // the reasons a tree may look wrong before any repair.
  function showWarnings(summary) {
    const warnings = (summary && summary.warnings) || [];
    els.warnings.hidden = warnings.length === 0;
    const [first, ...rest] = warnings;
    els.warnings.replaceChildren(
      h("summary", {}, rest.length ? `Learning warned ${warnings.length} times: ${first}` : `Learning warned: ${first || ""}`),
      ...(rest.length ? [h("ul", {}, ...rest.map((w) => h("li", {}, w)))] : []),
    );
  }

  async function switchModel(id, { keepMessage = false } = {}) {
    modelId = id;
    ui.selected = null;
    ui.checked.clear();
    ui.shown.clear();
    lastImpact = null;
    els.impact.textContent = "";
    const url = new URL(location.href);
    url.searchParams.set("model", String(id));
    history.replaceState(null, "", url);
    if (!keepMessage) say("");
    try {
      models = await repairApi.models();
      fillModels();
      showWarnings(models.find((m) => m.id === id));
      try {
        view = await repairApi.start(id);
        ctl.readOnly = false;
      } catch (e) {
        if (e.status !== 403) throw e;
        // may read but not repair (not a therapist): the stored model, read only
        view = readOnlyView(await repairApi.tree(id));
        ctl.readOnly = true;
      }
      draw({ focus: null });
      if (ctl.readOnly) {
        say("Read only: you can look at this model; repairing it is for therapists.", "info");
        return;
      }
      const state = await repairApi.impact(id).catch(() => null);
      if (state) showImpact(state);
    } catch (e) {
      say(`Could not open model ${id} for repair: ${e.message}`, "error");
    }
  }

  // ------------------------------------------------------------------ learning a new version
  // POST /api/v1/models runs as a job: its stage and progress show until the new model opens.
  async function learn() {
    const skills = els.learnSkills.value.trim();
    if (skills && !(Number.isInteger(Number(skills)) && Number(skills) >= 1)) {
      els.learnStatus.textContent = `Target skills must be a whole number of at least 1, not "${skills}".`;
      return;
    }
    const body = {
      preset: els.learnPreset.value,
      name: els.learnName.value.trim(),
      params: skills ? { n_skills: Number(skills) } : {},
    };
    els.learnStart.disabled = true;
    els.learnProgress.hidden = false;
    els.learnProgress.value = 0;
    els.learnStatus.textContent = "Starting…";
    try {
      const job = await repairApi.learn(body);
      const r = await repairApi.untilDone(
        job.job_id,
        (j) => {
          els.learnProgress.value = j.progress || 0;
          els.learnStatus.textContent = `${j.status === "queued" ? "Queued" : j.stage || "Learning"} · ${Math.round(100 * (j.progress || 0))}%`;
        },
        "learning failed",
      );
      els.learnProgress.value = 1;
      els.learnStatus.textContent =
        `Model #${r.model_id} learned: ${r.n_skills} skills, ${r.n_behaviors} behaviors, ${r.n_actions} actions` +
        (r.timing_s && r.timing_s.total !== undefined ? ` in ${r.timing_s.total.toFixed(1)} s` : "") +
        (r.warnings && r.warnings.length ? ` · ${r.warnings.length} warning(s): ${r.warnings[0]}` : "");
      await switchModel(r.model_id, { keepMessage: true }); // lists the models again itself
    } catch (e) {
      els.learnStatus.textContent = `Could not learn a model: ${e.message}`;
    } finally {
      els.learnStart.disabled = false;
    }
  }
  els.learnStart.addEventListener("click", learn);

  // ------------------------------------------------------------------ first render
  try {
    models = await repairApi.models();
  } catch (e) {
    say(`Could not list the models: ${e.message}`, "error");
    return;
  }
  if (!models.length) {
    els.tree.replaceChildren(h("p", {}, "No model yet: learn one below (or with tlfd learn)."));
    els.learnBox.open = true;
    return;
  }
  const asked = Number(new URLSearchParams(location.search).get("model"));
  const active = models.find((m) => m.active);
  const start = models.find((m) => m.id === asked) || active || models[models.length - 1];
  const tFetch = performance.now();
  await switchModel(start.id);
  const tDone = performance.now();
  performance.mark("repair-first-render");
  window.__repairTimings = {
    first_render_ms: Math.round(tDone), // since navigation start
    module_to_render_ms: Math.round(tDone - t0),
    draft_fetch_and_draw_ms: Math.round(tDone - tFetch),
    actions: view ? view.actions.length : 0,
    cards_in_dom: els.tree.querySelectorAll("[data-action]").length,
  };
}
