// The shell: picks the page from the URL and loads its module.
import { api } from "./api.js";
import { mountRobotView } from "./robot_view.js";

const pages = {
  "": () => import("./pages/sessions.js"),
  sessions: () => import("./pages/sessions.js"),
  repair: () => import("./pages/repair.js"),
  console: () => import("./pages/console.js"),
  login: () => import("./pages/login.js"),
};

async function main() {
  const name = location.pathname.replace(/^\/+|\/+$/g, "");
  for (const a of document.querySelectorAll("nav a[data-page]")) {
    if (a.dataset.page === (name || "sessions")) a.setAttribute("aria-current", "page");
  }
  const status = document.getElementById("status");
  api("/api/v1/health").then(
    (h) => { status.textContent = `${h.sessions} sessions stored · ${h.database}`; },
    (e) => { status.textContent = `service unreachable: ${e.message}`; },
  );
  const root = document.getElementById("page");
  const load = pages[name] || pages[""];
  const mod = await load();
  await mod.render(root);
  if (name === "console" || name === "repair") mountRobotView(document.getElementById("robot-view-host"));
}

main();
