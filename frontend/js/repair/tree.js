// Skills -> behaviors -> action cards. Cards are paged per behavior (PAGE at a time), so a
// model of thousands of actions puts only a few hundred cards in the DOM.
import { h, quoted } from "../dom.js";
import { renderSkillMap } from "./map.js";

export const PAGE = 12;

function actionLabel(a) {
  const flags = [a.hidden ? "hidden" : "", a.deleted ? "deleted" : "", a.moved ? "moved" : ""].filter(Boolean);
  return `Action ${a.id}: ${quoted(a.phrase)}, ${a.session} trial ${a.trial + 1}, ` +
    `${a.start_s.toFixed(1)} to ${a.end_s.toFixed(1)} s${flags.length ? ", " + flags.join(", ") : ""}`;
}

function card(a, ctl) {
  const checked = ctl.ui.checked.has(a.id);
  const box = h("input", {
    type: "checkbox",
    tabindex: -1,
    class: "card-check",
    "aria-label": `Select action ${a.id} to split it off`,
    checked,
  });
  box.addEventListener("click", (ev) => {
    ev.stopPropagation();
    ctl.toggleChecked(a.id);
  });
  const el = h(
    "li",
    {
      class: `card${a.hidden ? " is-hidden" : ""}${a.moved ? " is-moved" : ""}${a.id === ctl.ui.selected ? " is-selected" : ""}`,
      tabindex: 0,
      draggable: a.deleted || ctl.readOnly ? "false" : "true",
      dataset: { action: a.id },
      "aria-label": actionLabel(a),
      "aria-current": a.id === ctl.ui.selected ? "true" : null,
    },
    a.deleted || ctl.readOnly ? null : box,
    h("span", { class: "card-phrase" }, quoted(a.phrase)),
    h("span", { class: "card-where" }, `${a.session} · trial ${a.trial + 1} · ${a.start_s.toFixed(1)} s`),
    a.hidden ? h("span", { class: "tag" }, "hidden") : null,
    a.moved && !a.deleted ? h("span", { class: "tag tag-moved" }, "moved") : null,
  );
  el.addEventListener("click", () => ctl.select(a.id));
  el.addEventListener("dragstart", (ev) => {
    ev.dataTransfer.setData("text/plain", String(a.id));
    ev.dataTransfer.effectAllowed = "move";
    el.classList.add("is-dragging");
  });
  el.addEventListener("dragend", () => el.classList.remove("is-dragging"));
  return el;
}

function dropTarget(el, onDrop) {
  el.addEventListener("dragover", (ev) => {
    ev.preventDefault();
    ev.dataTransfer.dropEffect = "move";
    el.classList.add("is-over");
  });
  el.addEventListener("dragleave", (ev) => {
    if (!el.contains(ev.relatedTarget)) el.classList.remove("is-over");
  });
  el.addEventListener("drop", (ev) => {
    ev.preventDefault();
    el.classList.remove("is-over");
    const id = Number.parseInt(ev.dataTransfer.getData("text/plain"), 10);
    if (Number.isInteger(id)) onDrop(id);
  });
}

function nameEditor(kind, id, name, ctl, tag) {
  const heading = h(tag, { class: "name", id: `${kind}-name-${id}` }, name);
  if (ctl.readOnly) return [heading];
  const button = h(
    "button",
    { type: "button", class: "small", "aria-label": `Rename ${kind} ${quoted(name)}`, dataset: { focus: `rename-${kind}-${id}` } },
    "Rename",
  );
  button.addEventListener("click", () => {
    const input = h("input", { class: "rename", value: name, "aria-label": `New name for ${kind} ${quoted(name)}`, maxlength: 200 });
    heading.replaceChildren(input);
    button.hidden = true;
    input.focus();
    input.select();
    let closed = false;
    const close = (save) => {
      if (closed) return;
      closed = true;
      const value = input.value.trim();
      if (save && value && value !== name) ctl.rename(kind, id, value);
      else {
        heading.replaceChildren(name);
        button.hidden = false;
        button.focus();
      }
    };
    input.addEventListener("keydown", (ev) => {
      ev.stopPropagation(); // typing a name is not a shortcut
      if (ev.key === "Enter") close(true);
      else if (ev.key === "Escape") close(false);
    });
    input.addEventListener("blur", () => close(true));
  });
  return [heading, button];
}

function behaviorSection(s, b, view, ctl) {
  const shown = ctl.ui.shown.get(b.id) || PAGE;
  const typical = b.typical_action === null ? null : view.actions[b.typical_action];
  const checked = b.actions.filter((a) => ctl.ui.checked.has(a));
  const list = h("ul", { class: "cards", "aria-label": `Actions of ${b.name}` });
  for (const id of b.actions.slice(0, shown)) list.append(card(view.actions[id], ctl));
  const merge = h("button", { type: "button", class: "small", dataset: { focus: `merge-${b.id}` } }, "Merge…");
  merge.addEventListener("click", () => ctl.merge(b.id));
  const split = h(
    "button",
    { type: "button", class: "small", disabled: checked.length === 0, dataset: { focus: `split-${b.id}` } },
    checked.length ? `Split off ${checked.length} selected` : "Split off selected",
  );
  split.addEventListener("click", () => ctl.split(b.id, checked));
  const edits = ctl.readOnly ? [] : [merge, split];
  const section = h(
    "section",
    { class: "behavior drop", dataset: { behavior: b.id }, "aria-labelledby": `behavior-name-${b.id}` },
    h(
      "header",
      { class: "behavior-head" },
      ...nameEditor("behavior", b.id, b.name, ctl, "h3"),
      h(
        "span",
        { class: "meta" },
        `${b.n_actions} action${b.n_actions === 1 ? "" : "s"}` +
          (b.n_hidden ? ` · ${b.n_hidden} hidden` : "") +
          (typical ? ` · typically ${quoted(typical.phrase)}` : ""),
      ),
      ...edits,
    ),
    list,
  );
  if (b.actions.length > shown) {
    const more = h(
      "button",
      { type: "button", class: "more", dataset: { focus: `more-${b.id}` } },
      `Show ${Math.min(PAGE, b.actions.length - shown)} more (${shown} of ${b.actions.length} shown)`,
    );
    more.addEventListener("click", () => ctl.showMore(b.id));
    section.append(more);
  }
  dropTarget(section, (id) => ctl.reassign(id, b.id));
  return section;
}

function skillSection(s, view, ctl) {
  const open = !ctl.ui.collapsed.has(s.id);
  const typical = s.typical_action === null ? null : view.actions[s.typical_action];
  const toggle = h(
    "button",
    { type: "button", class: "toggle", "aria-expanded": String(open), "aria-label": `${open ? "Collapse" : "Expand"} skill ${quoted(s.name)}`, dataset: { focus: `toggle-${s.id}` } },
    open ? "▾" : "▸",
  );
  toggle.addEventListener("click", () => ctl.toggleSkill(s.id));
  const mapped = open && ctl.ui.maps.has(s.id);
  const mapButton = h(
    "button",
    { type: "button", class: "small", "aria-pressed": String(mapped), dataset: { focus: `map-${s.id}` } },
    mapped ? "Hide map" : "Map",
  );
  mapButton.addEventListener("click", () => ctl.toggleMap(s.id));
  const section = h(
    "section",
    { class: "skill", dataset: { skill: s.id }, "aria-labelledby": `skill-name-${s.id}` },
    h(
      "header",
      { class: "skill-head" },
      toggle,
      ...nameEditor("skill", s.id, s.name, ctl, "h2"),
      h(
        "span",
        { class: "meta" },
        `${s.behaviors.length} behavior${s.behaviors.length === 1 ? "" : "s"} · ${s.n_actions} actions · ${s.n_trials} trials` +
          (typical ? ` · typically ${quoted(typical.phrase)}` : ""),
      ),
      open ? mapButton : null,
    ),
  );
  if (mapped) {
    const box = h("div", { class: "skill-map", dataset: { mapSkill: s.id } }, h("p", { class: "muted" }, "Laying out the actions…"));
    section.append(box);
    ctl
      .skillMap(s)
      .then((m) => box.isConnected && renderSkillMap(box, s, view, ctl, m))
      .catch((e) => box.replaceChildren(h("p", { class: "msg msg-error" }, `No map: ${e.message}`)));
  }
  if (open) {
    const body = h("div", { class: "behaviors" });
    for (const b of s.behaviors) body.append(behaviorSection(s, b, view, ctl));
    section.append(body);
    if (ctl.readOnly) return section;
    const fresh = h(
      "div",
      { class: "new-behavior drop", dataset: { newIn: s.id } },
      `Drop an action here to start a new behavior in ${quoted(s.name)}`,
    );
    dropTarget(fresh, (id) => ctl.reassignNew(id, s.id));
    body.append(fresh);
  }
  return section;
}

function bin(title, ids, view, ctl, key, help) {
  if (!ids.length) return null;
  const shown = ctl.ui.shown.get(key) || PAGE;
  const list = h("ul", { class: "cards", "aria-label": title });
  for (const id of ids.slice(0, shown)) list.append(card(view.actions[id], ctl));
  const section = h("section", { class: `bin bin-${key}` }, h("h2", {}, `${title} (${ids.length})`), h("p", { class: "muted" }, help), list);
  if (ids.length > shown) {
    const more = h("button", { type: "button", class: "more", dataset: { focus: `more-${key}` } }, `Show more (${shown} of ${ids.length} shown)`);
    more.addEventListener("click", () => ctl.showMore(key));
    section.append(more);
  }
  return section;
}

export function renderTree(container, view, ctl) {
  const parts = view.skills.map((s) => skillSection(s, view, ctl));
  parts.push(
    bin("Deleted actions", view.deleted_actions, view, ctl, "deleted", "Excluded from the policy and never performed. Select one and press R (or Restore) to bring it back."),
    bin("Unassigned actions", view.pruned_actions, view, ctl, "pruned", "Clustering left these out: trials of a skill cluster too small to keep, and silent motion too rare to be a behavior (the wizard moving between actions). Drag one onto a behavior, or press M, to assign it."),
  );
  container.replaceChildren(...parts.filter(Boolean));
}
