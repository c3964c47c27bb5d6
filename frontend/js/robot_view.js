// The simulated robot's 3D view (viser's client, served by the app at /robot-view/ behind the
// login), in a panel under the Console and Repair pages. The frame loads only when opened.
import { api } from "./api.js";

export function mountRobotView(host) {
  const panel = document.createElement("details");
  panel.className = "robot-view card";
  const summary = document.createElement("summary");
  summary.textContent = "Robot view (simulated NAO, 3D)";
  const note = document.createElement("p");
  note.className = "muted";
  panel.append(summary, note);
  let frame = null;
  panel.addEventListener("toggle", async () => {
    if (!panel.open || frame) return;
    note.textContent = "Connecting to the robot…";
    let status;
    try {
      status = await api("/api/v1/robot/status");
    } catch (e) {
      note.textContent = `Robot status unavailable: ${e.message}`;
      return;
    }
    if (!status.connected || !status.view_url) {
      note.textContent = "The robot bridge is not running (start it with tlfd bridge; tlfd demo starts one).";
      return;
    }
    note.textContent = `${status.robot} · ${status.mode ?? ""}`;
    frame = document.createElement("iframe");
    frame.src = "/robot-view/";
    frame.title = "3D view of the simulated NAO";
    frame.className = "robot-view-frame";
    panel.append(frame);
  });
  host.append(panel);
  return panel;
}
