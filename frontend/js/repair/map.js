// A picture of one skill's clusters: each action a dot, placed so that actions alike in D_a
// sit close (metric MDS, GET /api/v1/models/{id}/skills/{skill}/map), coloured by the
// behavior the draft gives it. A dot among another colour's dots is a likely repair; lines
// join the selected action to its nearest actions.
import { h, quoted } from "../dom.js";

const SVG = "http://www.w3.org/2000/svg";
const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"];
const R = 0.035; // dot radius in map units (the map spans [-1, 1])

function svg(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) el.setAttribute(k, String(v));
  for (const c of children) el.append(c);
  return el;
}

export function renderSkillMap(box, skill, view, ctl, map) {
  const color = new Map(skill.behaviors.map((b, i) => [b.id, PALETTE[i % PALETTE.length]]));
  const name = new Map(skill.behaviors.map((b) => [b.id, b.name]));
  const plot = svg("svg", {
    viewBox: "-1.1 -1.1 2.2 2.2",
    class: "map-plot",
    role: "img",
    "aria-label": `Map of the ${map.points.length} actions of ${skill.name}, coloured by behavior`,
  });
  plot.append(svg("rect", { x: -1.1, y: -1.1, width: 2.2, height: 2.2, class: "map-bg" }));
  const links = svg("g", { class: "map-links" });
  plot.append(links);
  for (const p of map.points) {
    const a = view.actions[p.action];
    if (!a) continue;
    const c = color.get(a.behavior) || "#999";
    const dot = svg(
      "circle",
      {
        cx: p.x,
        cy: -p.y, // y up, as on paper
        r: a.id === ctl.ui.selected ? R * 1.6 : R,
        fill: a.hidden ? "none" : c,
        stroke: a.hidden ? c : "#fff",
        "stroke-width": a.hidden ? R * 0.6 : R * 0.3,
        class: `map-dot${a.id === ctl.ui.selected ? " is-selected" : ""}${a.moved ? " is-moved" : ""}`,
        "data-map-action": a.id,
      },
      svg("title", {}, `Action ${a.id}: ${quoted(a.phrase)} · ${name.get(a.behavior) || "?"}${a.hidden ? " · hidden" : ""}${a.moved ? " · moved" : ""}`),
    );
    dot.addEventListener("click", () => ctl.select(a.id));
    plot.append(dot);
  }
  const counts = new Map();
  for (const p of map.points) {
    const a = view.actions[p.action];
    if (a) counts.set(a.behavior, (counts.get(a.behavior) || 0) + 1);
  }
  const legend = h(
    "ul",
    { class: "map-legend" },
    skill.behaviors.map((b) =>
      h("li", {}, h("span", { class: "swatch", style: `background:${color.get(b.id)}` }), `${b.name} (${counts.get(b.id) || 0})`),
    ),
  );
  box.__map = map;
  box.__links = links;
  drawLinks(box, ctl.ui.selected);
  box.replaceChildren(
    plot,
    h(
      "div",
      { class: "map-side" },
      legend,
      h(
        "p",
        { class: "muted" },
        "Each dot is an action; alike actions (D_a: gesture and words) sit close. " +
          (map.gesture_weight !== null && map.gesture_weight !== 1
            ? `Gestures count ×${map.gesture_weight} against words here, as the clustering weighed them for this skill. `
            : "") +
          "Hollow: hidden. Click a dot to open it; lines join it to its nearest actions. " +
          `How well the flat picture keeps the distances: ${map.fit} (stress ${map.stress.toFixed(2)}).`,
      ),
    ),
  );
}

// Lines from the selected action to its nearest actions (in the distances, not the picture).
function drawLinks(box, id) {
  const { __map: map, __links: group } = box;
  if (!map || !group) return;
  group.replaceChildren();
  const at = new Map(map.points.map((p) => [p.action, p]));
  const from = at.get(id);
  if (!from) return;
  for (const n of from.nearest) {
    const to = at.get(n.action);
    if (!to) continue;
    group.append(
      svg(
        "line",
        { x1: from.x, y1: -from.y, x2: to.x, y2: -to.y, class: "map-link", "data-link-to": n.action },
        svg("title", {}, `Action ${n.action}: distance ${n.distance.toFixed(2)}`),
      ),
    );
  }
}

export function markSelected(root, id) {
  for (const box of root.querySelectorAll(".skill-map")) drawLinks(box, id);
  for (const el of root.querySelectorAll(".map-dot.is-selected")) {
    el.classList.remove("is-selected");
    el.setAttribute("r", R);
  }
  for (const el of root.querySelectorAll(`[data-map-action="${id}"]`)) {
    el.classList.add("is-selected");
    el.setAttribute("r", R * 1.6);
  }
}
