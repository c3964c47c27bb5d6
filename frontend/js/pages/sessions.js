// Sessions page: what is stored.
import { api } from "../api.js";

export async function render(root) {
  root.innerHTML = `<h1>Stored demonstrations</h1><div class="card"><table aria-label="Sessions">
    <thead><tr><th>Session</th><th>Participant</th><th>Wizard</th><th>Trials</th><th>Duration</th><th>Annotated</th><th></th></tr></thead>
    <tbody></tbody></table></div>`;
  const body = root.querySelector("tbody");
  const sessions = await api("/api/v1/sessions");
  if (!sessions.length) {
    body.innerHTML = `<tr><td colspan="7" class="muted">Nothing stored yet: run <code>tlfd import FILE</code> or <code>tlfd demo</code>.</td></tr>`;
    return;
  }
  for (const s of sessions) {
    const tr = document.createElement("tr");
    const cells = [s.id, s.participant, s.wizard, s.n_trials, `${(s.duration_s / 60).toFixed(1)} min`, s.has_annotations ? "yes" : "no"];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = String(text); // data never becomes HTML
      tr.append(td);
    }
    const link = document.createElement("a");
    link.href = `/api/v1/sessions/${encodeURIComponent(s.id)}/bundle`;
    link.download = `${s.id}.json`;
    link.textContent = "export";
    const td = document.createElement("td");
    td.append(link);
    tr.append(td);
    body.append(tr);
  }
}
