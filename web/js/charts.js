// A small SVG line chart for live training curves (no dependencies). Usage:
//   const chart = lineChart({ title, xlabel, ylabel });  root.append(chart.svg);
//   chart.update([{ name, x: [...], y: [...], dash: true? }]);
const NS = 'http://www.w3.org/2000/svg';
const PALETTE = ['#1f77b4', '#d62728', '#2ca02c', '#ff7f0e', '#9467bd', '#8c564b'];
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

const fmt = (v) => (v === 0 ? '0' : Math.abs(v) >= 1e4 || Math.abs(v) < 1e-3 ? v.toExponential(1) : String(+v.toPrecision(4)));

export function lineChart({ title = '', xlabel = '', ylabel = '', logY = false } = {}) {
  const svg = node('svg', { viewBox: `0 0 ${W} ${H}`, width: W, height: H, 'font-family': 'sans-serif', 'font-size': 11,
    role: 'img', 'aria-label': title, class: 'chart' });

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
    svg.append(node('rect', { x: ML, y: MT, width: W - ML - MR, height: H - MT - MB, fill: 'none', stroke: '#888' }));
    for (const t of xt) {
      svg.append(node('line', { x1: px(t), x2: px(t), y1: MT, y2: H - MB, stroke: '#eee' }));
      svg.append(node('text', { x: px(t), y: H - MB + 14, 'text-anchor': 'middle' }, fmt(t)));
    }
    for (const t of yt) {
      svg.append(node('line', { x1: ML, x2: W - MR, y1: pyT(t), y2: pyT(t), stroke: '#eee' }));
      svg.append(node('text', { x: ML - 4, y: pyT(t) + 4, 'text-anchor': 'end' }, logY ? fmt(10 ** t) : fmt(t)));
    }
    svg.append(node('text', { x: W / 2, y: 16, 'text-anchor': 'middle', 'font-weight': 'bold' }, title));
    svg.append(node('text', { x: (ML + W - MR) / 2, y: H - 6, 'text-anchor': 'middle' }, xlabel));
    svg.append(node('text', { transform: `translate(14,${(MT + H - MB) / 2}) rotate(-90)`, 'text-anchor': 'middle' }, ylabel));
    series.forEach((s, i) => {
      const color = s.color || PALETTE[i % PALETTE.length];
      const pts = s.x.map((x, j) => [x, s.y[j]]).filter(([x, y]) => isFinite(x) && y !== null && isFinite(y))
        .map(([x, y]) => `${px(x).toFixed(1)},${py(y).toFixed(1)}`).join(' ');
      if (pts) svg.append(node('polyline', { points: pts, fill: 'none', stroke: color, 'stroke-width': 1.6,
        'stroke-dasharray': s.dash ? '6 4' : '' }));
      const ly = MT + 12 + 14 * i;
      svg.append(node('line', { x1: W - MR - 120, x2: W - MR - 100, y1: ly - 4, y2: ly - 4, stroke: color, 'stroke-width': 2,
        'stroke-dasharray': s.dash ? '6 4' : '' }));
      svg.append(node('text', { x: W - MR - 96, y: ly }, s.name));
    });
  }

  update([]);
  return { svg, update };
}
