// The selected action: what was said, where it came from, its arm trajectory (uPlot), and
// what can be done with it.
import { h, quoted } from "../dom.js";

let uPlotModule = null;
let chart = null;

async function loadUPlot() {
  // Loaded when the first action is opened, so the page's first render does not wait for it.
  if (!uPlotModule) {
    if (!document.querySelector('link[data-uplot]')) {
      document.head.append(h("link", { rel: "stylesheet", href: "/static/vendor/uplot/uPlot.min.css", "data-uplot": "" }));
    }
    uPlotModule = (await import("/static/vendor/uplot/uPlot.esm.js")).default;
  }
  return uPlotModule;
}

// Channels of a joint frame (spec: l_hand, l_elbow, r_hand, r_elbow; x left, y forward, z up).
const SERIES = [
  { label: "left hand height (z)", col: 2, stroke: "#1f6feb", dash: [] },
  { label: "left hand forward (y)", col: 1, stroke: "#1f6feb", dash: [6, 4] },
  { label: "right hand height (z)", col: 8, stroke: "#cf222e", dash: [] },
  { label: "right hand forward (y)", col: 7, stroke: "#cf222e", dash: [6, 4] },
];

export async function drawTrajectory(target, detail) {
  const uPlot = await loadUPlot();
  if (chart) chart.destroy();
  chart = null;
  const n = detail.joints.length;
  const t = Array.from({ length: n }, (_, i) => i / detail.rate_hz);
  const data = [t, ...SERIES.map((s) => detail.joints.map((f) => f[s.col]))];
  const width = Math.max(260, Math.floor(target.clientWidth || 340));
  chart = new uPlot(
    {
      width,
      height: 170,
      scales: { x: { time: false } },
      axes: [{ label: "time in the action (s)" }, { label: "metres", size: 50 }],
      series: [{ label: "t (s)" }, ...SERIES.map((s) => ({ label: s.label, stroke: s.stroke, dash: s.dash, width: 2 }))],
      legend: { live: false },
    },
    data,
    target,
  );
  const range = (col) => {
    const v = detail.joints.map((f) => f[col]);
    return `${Math.min(...v).toFixed(2)} to ${Math.max(...v).toFixed(2)} m`;
  };
  target.setAttribute(
    "aria-label",
    `Chart of the hand trajectories over ${(n / detail.rate_hz).toFixed(1)} s: left hand height ${range(2)}, right hand height ${range(8)}`,
  );
}

export function renderDetail(panel, view, ctl) {
  const id = ctl.ui.selected;
  const a = id === null || id === undefined ? null : view.actions[id];
  if (!a) {
    panel.replaceChildren(
      h("h2", {}, "Action"),
      h("p", { class: "muted" }, "Select an action card (click it, or focus it and press Enter) to see its trajectory and what you can do with it."),
    );
    return;
  }
  const behavior = view.skills.flatMap((s) => s.behaviors.map((b) => ({ ...b, skill: s }))).find((b) => b.id === a.behavior);
  const where = a.deleted
    ? "Deleted"
    : behavior
      ? `${quoted(behavior.skill.name)} › ${quoted(behavior.name)}`
      : "Unassigned";
  const button = (label, onClick, attrs = {}) => {
    const b = h("button", { type: "button", ...attrs }, label);
    b.addEventListener("click", onClick);
    return b;
  };
  const chartBox = h("div", { class: "chart", role: "img", "aria-label": "Loading the trajectory chart…" });
  const chartTitle = h("h3", { class: "chart-title" }, "Hand trajectories (metres, demonstrator's body frame)");
  const buttons = ctl.readOnly
    ? []
    : a.deleted
    ? [button("Restore (R)", () => ctl.restore(a.id), { dataset: { focus: "detail-restore" } })]
    : [
        button("Move to… (M)", () => ctl.move(a.id), { dataset: { focus: "detail-move" } }),
        button(a.hidden ? "Show again (H)" : "Hide (H)", () => ctl.hide(a.id, !a.hidden), { dataset: { focus: "detail-hide" } }),
        button("Delete (Del)", () => ctl.del(a.id), { class: "danger", dataset: { focus: "detail-delete" } }),
      ];
  panel.replaceChildren(
    h("h2", {}, `Action ${a.id}`),
    h("p", { class: "detail-phrase" }, quoted(a.phrase)),
    h(
      "dl",
      { class: "facts" },
      h("dt", {}, "From"), h("dd", {}, `${a.session}, trial ${a.trial + 1}`),
      h("dt", {}, "Time"), h("dd", {}, `${a.start_s.toFixed(2)}–${a.end_s.toFixed(2)} s (${(a.end_s - a.start_s).toFixed(1)} s)`),
      h("dt", {}, "In"), h("dd", {}, where),
      h("dt", {}, "State"), h("dd", {}, [a.hidden ? "hidden (kept for the policy, never performed)" : "performed", a.moved ? "moved by this repair" : ""].filter(Boolean).join("; ")),
    ),
    chartTitle,
    chartBox,
    h("div", { class: "detail-buttons" }, ...buttons),
    h("div", { class: "detail-buttons" }, button("Replay on robot", () => ctl.replay(a.id), { dataset: { focus: "detail-replay" } })),
  );
  ctl.loadJoints(a.id).then(
    (detail) => {
      if (ctl.ui.selected === a.id && chartBox.isConnected) return drawTrajectory(chartBox, detail);
      return null;
    },
    (e) => {
      chartBox.textContent = `Trajectory not available: ${e.message}`;
    },
  );
}
