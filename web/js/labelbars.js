// A small SVG bar chart of a steering-label histogram ({"-0.3": n, ..., "0.3": n}), optionally
// with a second histogram drawn beside each bar (before/after a latency shift). The bars are the
// steering levels' keys as the server defines them (levelKeys() in steering.js).
const NS = 'http://www.w3.org/2000/svg';

function node(tag, attrs = {}) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
}

/** Bars for `hist` (and `after`, if given), one per key of `keys` in that order. Labels under
 * the bars when `labels` is true. */
export function labelBars(keys, hist, { after = null, width = 110, height = 34, labels = false, title = '' } = {}) {
  const h = hist || {};
  const counts = keys.map((k) => h[k] || 0);
  const counts2 = after ? keys.map((k) => after[k] || 0) : null;
  const max = Math.max(1, ...counts, ...(counts2 || []));
  const foot = labels ? 11 : 0;
  const svg = node('svg', { class: 'hist', width, height: height + foot, viewBox: `0 0 ${width} ${height + foot}`, role: 'img' });
  svg.setAttribute('aria-label', title || `labels ${keys.map((k, i) => `${k}:${counts[i]}`).join(' ')}`);
  const slot = width / keys.length;
  const bw = after ? slot * 0.4 : slot * 0.75;
  keys.forEach((k, i) => {
    const x = i * slot + (slot - (after ? 2 * bw : bw)) / 2;
    const bh = (counts[i] / max) * (height - 2);
    const r = node('rect', { class: 'bar', x, y: height - bh, width: bw, height: bh });
    const t = node('title');
    t.textContent = `${k} rad/s: ${counts[i]}${after ? ` → ${counts2[i]}` : ''}`;
    r.append(t);
    svg.append(r);
    if (after) {
      const bh2 = (counts2[i] / max) * (height - 2);
      svg.append(node('rect', { class: 'bar after', x: x + bw, y: height - bh2, width: bw, height: bh2 }));
    }
    if (labels) {
      const tx = node('text', { x: i * slot + slot / 2, y: height + 9 });
      tx.textContent = k;
      svg.append(tx);
    }
  });
  return svg;
}
