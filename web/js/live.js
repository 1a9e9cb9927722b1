// Live frames from /ws/live/<robot>: decode color and depth off the main thread
// (createImageBitmap) and draw them on canvases. Like the server, the browser keeps only the
// newest frame: while one is decoding, later arrivals replace each other in a one-slot mailbox,
// and each frame is acknowledged once shown (or replaced) so the server never runs ahead.
import { wsURL, nowMs } from './api.js';

const G2G_KEEP = 2000;

export class LiveView {
  /** colorCanvas, depthCanvas: <canvas>; onFrame(header, stats) after each draw. */
  constructor(robotId, colorCanvas, depthCanvas, onFrame) {
    this.robotId = robotId;
    this.canvases = [colorCanvas, depthCanvas];
    this.onFrame = onFrame;
    this.pending = null;
    this.busy = false;
    this.closed = false;
    this.stats = { frames: 0, skipped: 0, fps: 0, lastSeq: null, ageMs: null, g2gMs: null };
    this.times = [];
    // Glass-to-glass samples (capture -> drawn and painted), read by benchmarks and tests.
    window.__steerlabG2G = window.__steerlabG2G || [];
    this.connect();
  }

  connect() {
    if (this.closed) return;
    const ws = new WebSocket(wsURL(`/ws/live/${encodeURIComponent(this.robotId)}`));
    ws.binaryType = 'arraybuffer';
    ws.onmessage = (ev) => {
      if (this.pending) { this.stats.skipped += 1; this.ack(null); }
      this.pending = ev.data;
      this.pump();
    };
    ws.onclose = () => {
      this.connected = false;
      if (!this.closed) this.retry = setTimeout(() => this.connect(), 1000);
    };
    ws.onopen = () => { this.connected = true; };
    this.ws = ws;
  }

  async pump() {
    if (this.busy || !this.pending) return;
    this.busy = true;
    const buf = this.pending;
    this.pending = null;
    try {
      await this.draw(buf);
    } catch (e) {
      console.warn('live frame dropped:', e);
    }
    this.busy = false;
    if (this.pending) this.pump();
  }

  async draw(buf) {
    const n = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    const c0 = 4 + n;
    const parts = [
      new Blob([new Uint8Array(buf, c0, header.color_len)], { type: 'image/jpeg' }),
      header.depth_len ? new Blob([new Uint8Array(buf, c0 + header.color_len, header.depth_len)], { type: 'image/jpeg' }) : null,
    ];
    const bitmaps = await Promise.all(parts.map((b) => (b ? createImageBitmap(b) : null)));
    if (this.closed) return;
    bitmaps.forEach((bmp, i) => {
      if (!bmp) return;
      const cv = this.canvases[i];
      if (cv.width !== bmp.width) { cv.width = bmp.width; cv.height = bmp.height; }
      cv.getContext('2d').drawImage(bmp, 0, 0);
      bmp.close();
    });
    const captureMs = header.capture_ns / 1e6;
    // The frame is on screen at the next paint.
    await new Promise((r) => requestAnimationFrame(() => r()));
    const shown = nowMs();
    const s = this.stats;
    s.frames += 1;
    s.lastSeq = header.seq;
    s.g2gMs = shown - captureMs;
    s.ageMs = s.g2gMs;
    const g = window.__steerlabG2G;
    g.push({ seq: header.seq, robot: this.robotId, g2g_ms: s.g2gMs, server_ms: (header.sent_ns - header.capture_ns) / 1e6 });
    if (g.length > G2G_KEEP) g.splice(0, g.length - G2G_KEEP);
    this.times.push(shown);
    while (this.times.length && shown - this.times[0] > 2000) this.times.shift();
    s.fps = this.times.length > 1 ? (this.times.length - 1) / ((shown - this.times[0]) / 1000) : 0;
    this.ack(header.seq);
    this.onFrame(header, s);
  }

  // Flow control: tell the server a frame was shown (or replaced unseen), so that it sends
  // the next one. It keeps at most two frames in flight, never a backlog.
  ack(seq) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify({ ack: seq }));
  }

  close() {
    this.closed = true;
    clearTimeout(this.retry);
    if (this.ws) this.ws.close();
  }
}
