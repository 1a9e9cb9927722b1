// A small SVG line chart for live training curves (no dependencies). Usage:
//   const chart = lineChart({ title, xlabel, ylabel });  root.append(chart.svg);
//   chart.update([{ name, x: [...], y: [...], dash: true? }]);
// Colours come from the stylesheet (svg.chart in style.css), so axes, labels and legends read on
// the dark theme. Hovering (or touching) the plot shows the values of every series at the
// nearest x, in a tooltip that stays inside the chart.
const NS = 'http://www.w3.org/2000/svg';
export const PALETTE = ['#4aa3ff', '#ff7b7f', '#3ccf7a', '#f0b429', '#c39bff', '#e8a07a'];
const W = 520, H = 280, ML = 56, MR = 12, MT = 28, MB = 40;

function node(tag, attrs = {}, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

/** About n round tick values covering [lo, hi]. */
export function niceTicks(lo, hi, n = 5) {
  if (!isFinite(lo) || !isFinite(hi)) return [0];
  if (hi <= lo) hi = lo + (Math.abs(lo) || 1);
  const raw = (hi - lo) / n;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((s) => s * mag).find((s) => s >= raw) || 10 * mag;
  let t = Math.floor(lo / step) * step;
  const ticks = [+t.toPrecision(12)];
  while (t < hi - step * 1e-9) { t += step; ticks.push(+t.toPrecision(12)); } // last tick >= hi
  return ticks;
}

export const fmt = (v) => (v === 0 ? '0' : Math.abs(v) >= 1e4 || Math.abs(v) < 1e-3 ? v.toExponential(1) : String(+v.toPrecision(4)));

/** Index of the value in the sorted array xs nearest to x. */
function nearest(xs, x) {
  let lo = 0, hi = xs.length - 1;
  while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (xs[mid] < x) lo = mid; else hi = mid; }
  return Math.abs(xs[lo] - x) <= Math.abs(xs[hi] - x) ? lo : hi;
}

export function lineChart({ title = '', xlabel = '', ylabel = '', logY = false } = {}) {
  const svg = node('svg', { viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: 'img', 'aria-label': title, class: 'chart' });
  let view = null; // what the last update drew: series and the x/y mappings, for the tooltip

  function update(series) {
    svg.replaceChildren();
    const tf = (y) => (logY ? Math.log10(Math.max(y, 1e-12)) : y);
    const xs = series.flatMap((s) => s.x).filter(isFinite);
    const ys = series.flatMap((s) => s.y).filter((y) => y !== null && isFinite(y)).map(tf);
    const xt = niceTicks(xs.length ? Math.min(...xs) : 0, xs.length ? Math.max(...xs) : 1);
    const yt = niceTicks(ys.length ? Math.min(...ys) : 0, ys.length ? Math.max(...ys) : 1);
    const [x0, x1, y0, y1] = [xt[0], Math.max(xt.at(-1), xt[0] + 1e-12), yt[0], Math.max(yt.at(-1), yt[0] + 1e-12)];
    const px = (x) => ML + ((x - x0) / (x1 - x0)) * (W - ML - MR);
    const py = (y) => H - MB - ((tf(y) - y0) / (y1 - y0)) * (H - MT - MB);
    const pyT = (t) => H - MB - ((t - y0) / (y1 - y0)) * (H - MT - MB);
    for (const t of xt) {
      svg.append(node('line', { x1: px(t), x2: px(t), y1: MT, y2: H - MB, class: 'grid' }));
      svg.append(node('text', { x: px(t), y: H - MB + 14, 'text-anchor': 'middle' }, fmt(t)));
    }
    for (const t of yt) {
      svg.append(node('line', { x1: ML, x2: W - MR, y1: pyT(t), y2: pyT(t), class: 'grid' }));
      svg.append(node('text', { x: ML - 4, y: pyT(t) + 4, 'text-anchor': 'end' }, logY ? fmt(10 ** t) : fmt(t)));
    }
    svg.append(node('rect', { x: ML, y: MT, width: W - ML - MR, height: H - MT - MB, class: 'frame' }));
    svg.append(node('text', { x: W / 2, y: 16, 'text-anchor': 'middle', class: 'title' }, title));
    svg.append(node('text', { x: (ML + W - MR) / 2, y: H - 6, 'text-anchor': 'middle' }, xlabel));
    svg.append(node('text', { transform: `translate(14,${(MT + H - MB) / 2}) rotate(-90)`, 'text-anchor': 'middle' }, ylabel));
    const drawn = [];
    series.forEach((s, i) => {
      const color = s.color || PALETTE[i % PALETTE.length];
      const pts = s.x.map((x, j) => [x, s.y[j]]).filter(([x, y]) => isFinite(x) && y !== null && isFinite(y));
      if (pts.length) {
        svg.append(node('polyline', { points: pts.map(([x, y]) => `${px(x).toFixed(1)},${py(y).toFixed(1)}`).join(' '),
          fill: 'none', stroke: color, 'stroke-width': 1.8, 'stroke-dasharray': s.dash ? '6 4' : '' }));
        drawn.push({ name: s.name, color, x: pts.map((p) => p[0]), y: pts.map((p) => p[1]) });
      }
      const ly = MT + 12 + 14 * i;
      svg.append(node('line', { x1: W - MR - 120, x2: W - MR - 100, y1: ly - 4, y2: ly - 4, stroke: color, 'stroke-width': 2,
        'stroke-dasharray': s.dash ? '6 4' : '' }));
      svg.append(node('text', { x: W - MR - 96, y: ly, class: 'legend' }, s.name));
    });
    view = { drawn, px, py, x0, x1 };
    svg.append(tip.g, hit);
    tip.g.setAttribute('visibility', 'hidden');
  }

  // ---- hover: a cursor line, a dot per series and a box with the values ------------------
  const tip = { g: node('g', { class: 'tip', 'pointer-events': 'none' }) };
  const hit = node('rect', { x: ML, y: MT, width: W - ML - MR, height: H - MT - MB, fill: 'transparent', class: 'hit' });
  function show(ev) {
    if (!view || !view.drawn.length) return;
    const box = svg.getBoundingClientRect();
    const sx = ((ev.clientX - box.left) / box.width) * W;
    const x = view.x0 + ((sx - ML) / (W - ML - MR)) * (view.x1 - view.x0);
    const first = view.drawn[0];
    const xv = first.x[nearest(first.x, x)];
    const rows = view.drawn.map((s) => { const j = nearest(s.x, xv); return { ...s, xj: s.x[j], yj: s.y[j] }; });
    const cx = view.px(xv);
    const lines = [`${xlabel || 'x'} ${fmt(xv)}`, ...rows.map((r) => `${r.name}: ${fmt(r.yj)}`)];
    const bw = 12 + 7 * Math.max(...lines.map((l) => l.length)), bh = 8 + 14 * lines.length;
    const bx = cx + 10 + bw > W - MR ? cx - 10 - bw : cx + 10;
    tip.g.replaceChildren(node('line', { x1: cx, x2: cx, y1: MT, y2: H - MB, class: 'cursor' }),
      ...rows.map((r) => node('circle', { cx: view.px(r.xj), cy: view.py(r.yj), r: 3.5, fill: r.color })),
      node('rect', { x: bx, y: MT + 4, width: bw, height: bh, rx: 4, class: 'tipbox' }),
      ...lines.map((l, k) => node('text', { x: bx + 6, y: MT + 18 + 14 * k }, l)));
    tip.g.setAttribute('visibility', 'visible');
    svg.dataset.hover = lines.join(' · ');
  }
  hit.addEventListener('pointermove', show);
  hit.addEventListener('pointerdown', show);
  hit.addEventListener('pointerleave', () => { tip.g.setAttribute('visibility', 'hidden'); delete svg.dataset.hover; });

  update([]);
  return { svg, update };
}
