// The Repair page's REST calls: every change names the draft revision it was made on.
import { api } from "../api.js";

const M = "/api/v1/models";

// Poll a job (GET /api/v1/jobs/{id}) until it ends: onProgress(job) while it runs; resolves
// with its result, rejects with its error.
async function untilDone(jobId, onProgress, failed) {
  for (;;) {
    const j = await api(`/api/v1/jobs/${jobId}`);
    if (j.status === "succeeded") return j.result;
    if (j.status === "failed") throw new Error(j.error || failed);
    onProgress(j);
    await new Promise((r) => setTimeout(r, 500));
  }
}

export const repairApi = {
  models: () => api(M),
  tree: (model) => api(`${M}/${model}`),
  start: (model) => api(`${M}/${model}/drafts`, { method: "POST" }),
  draft: (model) => api(`${M}/${model}/draft`),
  op: (model, revision, op) => api(`${M}/${model}/draft/ops`, { method: "POST", body: { revision, op } }),
  undo: (model, revision) => api(`${M}/${model}/draft/undo`, { method: "POST", body: { revision } }),
  redo: (model, revision) => api(`${M}/${model}/draft/redo`, { method: "POST", body: { revision } }),
  save: (model, revision, name) =>
    api(`${M}/${model}/draft/save`, { method: "POST", body: { revision, name: name || null } }),
  rebase: (model, revision) => api(`${M}/${model}/draft/rebase`, { method: "POST", body: { revision } }),
  discard: (model, revision) =>
    api(`${M}/${model}/draft`, { method: "DELETE", headers: { "If-Match": String(revision) } }),
  activate: (model) => api(`${M}/${model}/activate`, { method: "POST" }),
  action: (model, action) => api(`${M}/${model}/actions/${action}`),
  skillMap: (model, skill) => api(`${M}/${model}/skills/${skill}/map`),
  audit: (model, limit = 100) => api(`${M}/${model}/audit?limit=${limit}`),
  measureImpact: (model) => api(`${M}/${model}/draft/impact`, { method: "POST" }),
  impact: (model) => api(`${M}/${model}/draft/impact`),
  untilDone,
  learn: (body) => api(M, { method: "POST", body }),
  perform: (model, action) =>
    api("/api/v1/robot/perform", { method: "POST", body: { model_id: model, action_id: action } }),
};
