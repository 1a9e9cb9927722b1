// The control socket /ws/control/<robot>: role (operator/viewer), intents, a 10 Hz heartbeat,
// and command round-trip times from the server's acks.
import { wsURL, nowMs } from './api.js';

export class ControlSocket {
  /** handlers: {onRole, onControl, onState, onAck, onError, onStatus} */
  constructor(robotId, name, handlers) {
    this.robotId = robotId;
    this.name = name;
    this.h = handlers;
    this.cid = 0;
    this.sentAt = new Map();
    this.closed = false;
    this.open = false;
    window.__steerlabIntents = window.__steerlabIntents || [];
    this.connect();
  }

  connect() {
    if (this.closed) return;
    const url = wsURL(`/ws/control/${encodeURIComponent(this.robotId)}?name=${encodeURIComponent(this.name)}`);
    const ws = new WebSocket(url);
    ws.onopen = () => { this.open = true; this.h.onStatus?.(true); };
    ws.onclose = () => {
      this.open = false;
      this.h.onStatus?.(false);
      if (!this.closed) this.retry = setTimeout(() => this.connect(), 1000);
    };
    ws.onmessage = (ev) => this.dispatch(JSON.parse(ev.data));
    this.ws = ws;
    clearInterval(this.beat);
    this.beat = setInterval(() => this.raw({ type: 'ping', t: nowMs() }), 100);
  }

  dispatch(m) {
    switch (m.type) {
      case 'role': this.h.onRole?.(m); break;
      case 'control': this.h.onControl?.(m); break;
      case 'state': this.h.onState?.(m.state, m); break;
      case 'pong': this.wsRttMs = nowMs() - m.t; break;
      case 'sent': {
        const rec = window.__steerlabIntents.find((r) => r.cid === m.cid && r.robot === this.robotId);
        if (rec) rec.seq = m.seq;
        break;
      }
      case 'ack': {
        const t0 = this.sentAt.get(m.cid);
        this.sentAt.delete(m.cid);
        for (const k of this.sentAt.keys()) if (k < m.cid) this.sentAt.delete(k);
        if (t0 !== undefined) this.h.onAck?.(nowMs() - t0, m);
        break;
      }
      case 'error': this.h.onError?.(m.message, m); break;
      default: break;
    }
  }

  raw(msg) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) { this.ws.send(JSON.stringify(msg)); return true; }
    return false;
  }

  /** Send an intent (left/right/straight/go/stop/level); returns its client id. */
  intent(intent, extra = {}, t0 = nowMs()) {
    const cid = ++this.cid;
    this.sentAt.set(cid, t0);
    // Intent log (client id, time of the input event, command seq once the server says):
    // benchmarks join it with the agent's apply times.
    const log = window.__steerlabIntents;
    log.push({ cid, t0, intent, robot: this.robotId, seq: null });
    if (log.length > 1000) log.splice(0, log.length - 1000);
    if (this.sentAt.size > 64) this.sentAt.delete(this.sentAt.keys().next().value);
    this.raw({ type: 'intent', intent, cid, ...extra });
    return cid;
  }

  estop() { return this.raw({ type: 'estop' }); }
  takeover() { return this.raw({ type: 'takeover' }); }
  release() { return this.raw({ type: 'release' }); }

  /** Close for good: no more handler calls (the page that owned them may be gone). */
  close() {
    this.closed = true;
    clearInterval(this.beat);
    clearTimeout(this.retry);
    if (this.ws) {
      this.ws.onopen = null;
      this.ws.onclose = null;
      this.ws.onmessage = null;
      this.ws.close();
    }
  }
}
