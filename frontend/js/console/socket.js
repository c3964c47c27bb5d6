// The console's WebSocket to /api/v1/live/{id}/console: pushes in, commands out.
// Commands carry an id and stay in an outbox until the server acknowledges them; after a
// dropped connection they are sent again, and the server answers a repeated id with its first
// result, so a decision is never lost nor recorded twice.
import { uid } from "../dom.js";

export class LiveSocket {
  constructor(liveId, { onMessage, onStatus, takeover = false }) {
    this.liveId = liveId;
    this.onMessage = onMessage;
    this.onStatus = onStatus;
    this.takeover = takeover;
    this.outbox = new Map(); // command_id -> {msg, resolve, reject}
    this.ws = null;
    this.closed = false;
    this.backoff = 250;
    this.refused = null;
    this.connect();
    this.pinger = setInterval(() => this.send({ type: "ping", t: performance.now() }), 5000);
  }

  url() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const q = this.takeover ? "?takeover=true" : "";
    return `${proto}://${location.host}/api/v1/live/${this.liveId}/console${q}`;
  }

  connect() {
    if (this.closed) return;
    this.onStatus("connecting");
    const ws = new WebSocket(this.url());
    this.ws = ws;
    ws.onopen = () => {
      this.backoff = 250;
      this.takeover = false; // taken over once; a reconnect must not take it again
      this.onStatus("open");
      for (const { msg } of this.outbox.values()) ws.send(JSON.stringify(msg)); // resend unacknowledged
    };
    ws.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      if (msg.type === "ack" && msg.command_id && this.outbox.has(msg.command_id)) {
        const entry = this.outbox.get(msg.command_id);
        this.outbox.delete(msg.command_id);
        if (msg.ok) entry.resolve(msg.result);
        else entry.reject(Object.assign(new Error(msg.detail), { status: msg.status }));
      }
      if (msg.type === "error" && msg.status === 409) this.refused = msg.detail;
      this.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.closed) return;
      if (ev.code === 4409 || ev.code === 4404 || ev.code === 1008) {
        this.closed = true; // another wizard holds it, it is gone, or we are not allowed
        for (const e of this.outbox.values()) e.reject(new Error(this.refused || ev.reason || "connection refused"));
        this.outbox.clear();
        this.onStatus("refused", this.refused || ev.reason);
        return;
      }
      this.onStatus("reconnecting");
      setTimeout(() => this.connect(), this.backoff);
      this.backoff = Math.min(this.backoff * 2, 4000);
    };
  }

  get open() {
    return this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  send(msg) {
    if (this.open) this.ws.send(JSON.stringify(msg));
  }

  command(command) {
    const command_id = uid();
    const msg = { type: "command", command_id, command };
    return new Promise((resolve, reject) => {
      this.outbox.set(command_id, { msg, resolve, reject });
      this.send(msg); // if closed, it goes out on reconnect
    });
  }

  // For tests and the benchmark page: drop the connection as a network would.
  drop() {
    if (this.ws) this.ws.close(4000, "dropped");
  }

  close() {
    this.closed = true;
    clearInterval(this.pinger);
    if (this.ws) this.ws.close(1000);
  }
}
