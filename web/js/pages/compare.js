// The Compare page (#/compare?ids=RUN1,RUN2): several runs side by side, as the paper compares
// NetConEmb and NetGated: Tables 2 and 3 (Table 3 with its figure: grouped bars, one colour per
// run), the loss curves of all runs overlaid (Fig. 7), and the scatter and residual plots side by
// side with shared axes (Figs. 8 and 9), each with its caption; downloads of the figures (zip of SVG, PDF and 300 dpi PNG) and of the HTML comparison.
// Data: GET /api/runs/compare?ids=..., figures from /api/runs/compare/figure/<file>?ids=...
import { getJSON } from '../api.js';
import { el } from '../format.js';
import { num, table, figureGallery } from '../lab.js';

export async function mount(root, ctx) {
  const ids = (ctx.params.get('ids') || '').split(',').filter(Boolean);
  const box = el('div', { class: 'lab' }, el('h1', {}, 'Compare runs'));
  root.append(box);
  if (!ids.length) {
    box.append(el('p', {}, 'No runs chosen: tick runs on the ', el('a', { href: '#/runs' }, 'Runs page'), ' and press Compare selected.'));
    return undefined;
  }
  const q = encodeURIComponent(ids.join(','));
  const status = el('p', { class: 'muted', role: 'status' }, `comparing ${ids.join(', ')}…`);
  box.append(status);
  let res;
  try {
    res = await getJSON(`/api/runs/compare?ids=${q}`);
  } catch (e) {
    status.replaceWith(el('p', { class: 'error' }, `Cannot compare: ${e.message}`));
    return undefined;
  }
  const fmtRow = (r) => r.map((v) => (typeof v === 'number' ? num(v) : v));
  const src = (name) => `/api/runs/compare/figure/${name}?ids=${q}`;
  const ablation = res.figures.filter((f) => f.name === 'ablation');  // drawn under Table 3
  const others = res.figures.filter((f) => f.name !== 'ablation');
  status.replaceWith(el('p', {}, 'Runs: ', ...ids.flatMap((id, i) => [i ? ', ' : '', el('a', { href: `#/run?id=${encodeURIComponent(id)}` }, id)])),
    el('div', { class: 'toolbar downloads' }, 'Download: ',
      res.figures.length ? el('a', { href: `/api/runs/compare/figures.zip?ids=${q}`, download: 'compare-figures.zip', id: 'figures-zip' },
        'figures (SVG, PDF, PNG 300 dpi)') : null,
      el('a', { href: `/api/runs/compare.html?ids=${q}`, target: '_blank', rel: 'noopener' }, 'comparison as HTML')),
    el('h2', {}, 'Test metrics (Table 2)'), table(res.table2.headers, res.table2.rows.map(fmtRow)),
    el('h2', {}, 'Ablation (Table 3)'), table(res.table3.headers, res.table3.rows.map(fmtRow)),
    ...(ablation.length ? [figureGallery(ablation, src)] : []),
    ...Object.entries(res.notes || {}).map(([run, notes]) => el('p', { class: 'muted' }, `${run}: ${notes.join(' ')}`)));
  if (others.length) {
    box.append(el('h2', {}, 'Figures'), figureGallery(others, src));
  } else if (!res.figures.length) {
    box.append(el('p', { class: 'muted' }, 'No figures yet: the runs have no finished epochs or test predictions.'));
  }
  return undefined;
}
