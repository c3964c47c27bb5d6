// Repair page: filled in by its own issue.
export async function render(root) {
  root.innerHTML = `<h1>Repair</h1><p class="muted">This page arrives with its issue.</p>`;
}
