// A front view of a tracked upper body (the bundle's 12 channels: hands and elbows, metres,
// x to the person's left, z up, origin between the shoulders), drawn as a mirror: the
// person's left hand on the viewer's right, as a wizard facing the child sees it.
const SHOULDER_M = 0.17; // the tracker gives no shoulders: a typical half-width
const TRAIL_S = 2.0;

export class SkeletonView {
  constructor(canvas, { color = "#1f6feb", label = "" } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.color = color;
    this.label = label;
    this.frames = []; // [t, frame|null]
    this.lastT = null;
  }

  push(frames) {
    for (const f of frames) this.frames.push(f);
    if (this.frames.length) this.lastT = this.frames[this.frames.length - 1][0];
    const keepFrom = (this.lastT ?? 0) - TRAIL_S;
    while (this.frames.length && this.frames[0][0] < keepFrom) this.frames.shift();
    this.draw();
  }

  reset() {
    this.frames = [];
    this.draw();
  }

  project(x, z) {
    const { width: w, height: ht } = this.canvas;
    const s = Math.min(w, ht) / 1.9;
    return [w / 2 - x * s, ht * 0.38 - z * s];
  }

  draw(note = "") {
    const { ctx, canvas } = this;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#fbfbfa";
    ctx.fillRect(0, 0, canvas.width, canvas.height);
    ctx.fillStyle = "#5d6670";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(this.label, 8, 16);
    const last = [...this.frames].reverse().find(([, f]) => f);
    if (!last) {
      ctx.fillText(note || "no tracking yet", 8, canvas.height - 10);
      return;
    }
    // hand trails: where the hands went over the last two seconds
    for (const k of [0, 6]) {
      ctx.beginPath();
      let started = false;
      for (const [, f] of this.frames) {
        if (!f || f[k] === null || f[k + 2] === null) { started = false; continue; }
        const [px, py] = this.project(f[k], f[k + 2]);
        if (started) ctx.lineTo(px, py); else ctx.moveTo(px, py);
        started = true;
      }
      ctx.strokeStyle = k === 0 ? "rgba(31,111,235,.35)" : "rgba(179,89,0,.35)";
      ctx.lineWidth = 2;
      ctx.stroke();
    }
    const f = last[1];
    const [hx, hy] = this.project(0, 0.2);
    ctx.strokeStyle = "#1d232a";
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.arc(hx, hy, 14, 0, 2 * Math.PI);
    ctx.stroke();
    const shoulders = [[SHOULDER_M, 0], [-SHOULDER_M, 0]];
    const [l1, l2] = [this.project(...shoulders[0]), this.project(...shoulders[1])];
    ctx.beginPath();
    ctx.moveTo(...l1);
    ctx.lineTo(...l2);
    ctx.stroke();
    for (const [side, k] of [[0, 0], [1, 6]]) {
      const hand = [f[k], f[k + 2]];
      const elbow = [f[k + 3], f[k + 5]];
      if ([...hand, ...elbow].some((v) => v === null)) continue;
      ctx.strokeStyle = side === 0 ? "#1f6feb" : "#b35900";
      ctx.beginPath();
      ctx.moveTo(...this.project(...shoulders[side]));
      ctx.lineTo(...this.project(...elbow));
      ctx.lineTo(...this.project(...hand));
      ctx.stroke();
      ctx.fillStyle = ctx.strokeStyle;
      ctx.beginPath();
      ctx.arc(...this.project(...hand), 5, 0, 2 * Math.PI);
      ctx.fill();
    }
    ctx.fillStyle = "#5d6670";
    if (note) ctx.fillText(note, 8, canvas.height - 10);
  }

  // Play a recorded window (replayable evidence): frames at rate_hz, then hold the last one.
  replay(frames, rateHz, note = "") {
    cancelAnimationFrame(this.anim);
    const start = performance.now();
    const step = () => {
      const i = Math.min(frames.length, Math.floor(((performance.now() - start) / 1000) * rateHz));
      this.frames = frames.slice(Math.max(0, i - rateHz * TRAIL_S), i).map((f, j) => [j / rateHz, f]);
      this.draw(note);
      if (i < frames.length) this.anim = requestAnimationFrame(step);
    };
    step();
  }
}
