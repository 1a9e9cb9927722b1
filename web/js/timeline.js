// The session timeline: a canvas showing, over capture time, the steering applied (recorded)
// and the effective label (after relabels), the commands sent, frames removed by trims and
// excludes, relabelled ranges, collision / watchdog / gap / take-over markers, the selection and the
// playhead. Drag to scrub; shift-drag (or the In/Out buttons of the viewer) to select a range.
//
//   const tl = createTimeline(canvas, data, { levels, onSeek: (i) => ..., onSelect: (a, b) => ... });
//   tl.setFrame(i); tl.setData(data); tl.setSelection(a, b); tl.destroy();
// `data` is GET /api/sessions/{id}/timeline; `levels` the steering levels in rad/s (GET /api/steering).

const PAD = 8;
const COLORS = {
  applied: '#8b97a5', label: '#4aa3ff', sent: '#f0b429', removed: 'rgba(255,90,95,0.18)', trim: 'rgba(139,151,165,0.28)',
  exclude: '#ff5a5f', relabel: '#f0b429', sel: 'rgba(74,163,255,0.22)', head: '#ffffff', grid: '#2b343e',
  collision: '#ff5a5f', watchdog: '#ff9f1a', gap: '#b58cff', overflow: '#b58cff', recovered: '#3ccf7a', seq_reset: '#b58cff',
  takeover: '#ff7f0e', handback: '#2ca02c',
};

function lowerBound(arr, v) {
  let lo = 0;
  let hi = arr.length;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (arr[mid] < v) lo = mid + 1; else hi = mid;
  }
  return lo;
}

export function createTimeline(canvas, data, { levels, onSeek = () => {}, onSelect = () => {} }) {
  const hardest = Math.max(...levels.map(Math.abs));
  const yRange = hardest * 7 / 6; // rad/s at the plot's edge: the hardest turn with a margin
  let d = data;
  let frame = 0;
  let sel = null;
  let dragging = null;
  const ctx = canvas.getContext('2d');

  const width = () => canvas.clientWidth || 800;
  const xOfT = (t) => PAD + (d.duration_s > 0 ? t / d.duration_s : 0) * (width() - 2 * PAD);
  const xOf = (i) => xOfT(d.t_s[Math.max(0, Math.min(d.n - 1, i))]);
  function frameAt(x) {
    const t = ((x - PAD) / Math.max(1, width() - 2 * PAD)) * d.duration_s;
    const j = lowerBound(d.t_s, t);
    if (j <= 0) return 0;
    if (j >= d.n) return d.n - 1;
    return t - d.t_s[j - 1] <= d.t_s[j] - t ? j - 1 : j;
  }

  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = width();
    const h = canvas.clientHeight || 150;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const top = 16;
    const plotH = h - top - 34;
    const yOf = (a) => top + plotH / 2 - (a / yRange) * (plotH / 2);
    const frameW = Math.max(1, (w - 2 * PAD) / Math.max(1, d.n));
    // removed frames
    ctx.fillStyle = COLORS.removed;
    for (let i = 0; i < d.n; i += 1) if (!d.keep[i]) ctx.fillRect(xOf(i) - frameW / 2, top, frameW + 0.5, plotH);
    // grid at the steering levels
    ctx.strokeStyle = COLORS.grid;
    ctx.lineWidth = 1;
    for (const a of [-hardest, 0, hardest]) { ctx.beginPath(); ctx.moveTo(PAD, yOf(a)); ctx.lineTo(w - PAD, yOf(a)); ctx.stroke(); }
    const step = (xs, ys, color, lw) => {
      ctx.strokeStyle = color;
      ctx.lineWidth = lw;
      ctx.beginPath();
      for (let i = 0; i < xs.length; i += 1) {
        const x = xs[i];
        const y = yOf(ys[i]);
        if (i === 0) ctx.moveTo(x, y); else { ctx.lineTo(x, yOf(ys[i - 1])); ctx.lineTo(x, y); }
      }
      ctx.stroke();
    };
    step(d.sent.t_s.map(xOfT), d.sent.angular, COLORS.sent, 1);
    step(d.t_s.map(xOfT), d.applied, COLORS.applied, 2);
    step(d.t_s.map(xOfT), d.label, COLORS.label, 1.5);
    // edits, in a band under the plot
    const band = top + plotH + 4;
    ctx.font = '10px system-ui, sans-serif';
    ctx.textBaseline = 'top';
    for (const e of d.edits) {
      if (e.superseded) continue;
      const x0 = xOf(e.start) - frameW / 2;
      const x1 = xOf(e.end - 1) + frameW / 2;
      if (e.kind === 'trim') {
        ctx.fillStyle = COLORS.trim;
        ctx.fillRect(PAD, band, x0 - PAD, 12);
        ctx.fillRect(x1, band, w - PAD - x1, 12);
        ctx.fillStyle = '#cfd6de';
        ctx.fillText(`trim −${e.removes}`, PAD + 2, band + 14);
      } else {
        ctx.fillStyle = COLORS[e.kind];
        ctx.fillRect(x0, band, Math.max(2, x1 - x0), 12);
        ctx.fillStyle = '#e6ebf0';
        ctx.fillText(e.kind === 'exclude' ? `−${e.removes}` : `~${e.changes}`, x0 + 1, band + 14);
      }
    }
    // markers on top
    for (const m of d.markers) {
      const x = xOf(m.frame);
      ctx.fillStyle = COLORS[m.type] || COLORS.gap;
      ctx.beginPath();
      ctx.moveTo(x - 4, 2); ctx.lineTo(x + 4, 2); ctx.lineTo(x, 11); ctx.closePath();
      ctx.fill();
    }
    if (sel) {
      const [a, b] = sel[0] <= sel[1] ? sel : [sel[1], sel[0]];
      ctx.fillStyle = COLORS.sel;
      ctx.fillRect(xOf(a) - frameW / 2, top, xOf(b) - xOf(a) + frameW, plotH);
    }
    ctx.strokeStyle = COLORS.head;
    ctx.lineWidth = 1.5;
    ctx.beginPath(); ctx.moveTo(xOf(frame), 0); ctx.lineTo(xOf(frame), h); ctx.stroke();
  }

  function pointer(ev) {
    const r = canvas.getBoundingClientRect();
    return frameAt(ev.clientX - r.left);
  }
  function down(ev) {
    canvas.setPointerCapture(ev.pointerId);
    const i = pointer(ev);
    dragging = ev.shiftKey ? { mode: 'select', from: i } : { mode: 'seek' };
    if (dragging.mode === 'select') { sel = [i, i]; onSelect(i, i); }
    onSeek(i);
  }
  function move(ev) {
    if (!dragging) return;
    const i = pointer(ev);
    if (dragging.mode === 'select') { sel = [dragging.from, i]; onSelect(Math.min(dragging.from, i), Math.max(dragging.from, i)); }
    onSeek(i);
  }
  function up() { dragging = null; }
  canvas.addEventListener('pointerdown', down);
  canvas.addEventListener('pointermove', move);
  canvas.addEventListener('pointerup', up);
  canvas.addEventListener('pointercancel', up);
  const ro = new ResizeObserver(() => draw());
  ro.observe(canvas);
  draw();

  return {
    setFrame(i) { frame = i; draw(); },
    setData(nd) { d = nd; draw(); },
    setSelection(a, b) { sel = a === null || a === undefined ? null : [a, b]; draw(); },
    frameAt,
    destroy() {
      ro.disconnect();
      canvas.removeEventListener('pointerdown', down);
      canvas.removeEventListener('pointermove', move);
      canvas.removeEventListener('pointerup', up);
      canvas.removeEventListener('pointercancel', up);
    },
  };
}
