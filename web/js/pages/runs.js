// The Runs page: every training run with its status and test metrics, a form to start a new
// run (queued as a job), the job queue, and a side-by-side comparison of the runs you tick
// (the paper's Tables 2 and 3). Data: GET /api/runs, /api/jobs, /api/runs/compare.
import { getJSON, postJSON } from '../api.js';
import { el } from '../format.js';

const STYLE = `.lab table{border-collapse:collapse;margin:.5em 0}.lab td,.lab th{border:1px solid #ccc;padding:3px 8px;text-align:right}
.lab th{background:#f4f4f4}.lab td:first-child,.lab th:first-child{text-align:left}.lab form label{margin-right:1em}
.lab input[type=number]{width:6em}.lab section{margin:1.5em 0}`;

const num = (v, d = 4) => (v === null || v === undefined ? '–' : (+v).toPrecision(d));

function table(headers, rows) {
  return el('table', {}, el('tr', {}, headers.map((h) => el('th', {}, h))),
    rows.map((r) => el('tr', {}, r.map((c) => el('td', {}, c instanceof Node ? c : String(c ?? '–'))))));
}

async function datasetOptions() {
  try {
    const list = await getJSON('/api/datasets');
    return (Array.isArray(list) ? list : list.datasets || []).map((d) => d.id);
  } catch (e) {
    return [];
  }
}

function newRunForm(datasets, onCreated) {
  const status = el('span', { class: 'muted' });
  const field = (label, input) => el('label', {}, `${label} `, input);
  const dataset = datasets.length
    ? el('select', { name: 'dataset_id' }, datasets.map((d) => el('option', { value: d }, d)))
    : el('input', { name: 'dataset_id', placeholder: 'dataset id', required: true });
  const form = el('form', {},
    field('Dataset', dataset),
    field('Model', el('select', { name: 'model' }, el('option', { value: 'netconemb' }, 'NetConEmb'), el('option', { value: 'netgated' }, 'NetGated'))),
    field('Size', el('select', { name: 'preset' }, el('option', { value: 'paper' }, 'paper'), el('option', { value: 'tiny' }, 'tiny (smoke test)'))),
    field('Epochs', el('input', { name: 'epochs', type: 'number', value: 200, min: 1 })),
    field('lr', el('input', { name: 'lr', type: 'number', value: 0.0001, step: 'any', min: 0 })),
    field('Seed', el('input', { name: 'seed', type: 'number', value: 0 })),
    field('Early stop patience', el('input', { name: 'patience', type: 'number', value: 0, min: 0 })),
    field('then export', el('input', { name: 'export', type: 'checkbox' })),
    el('button', { type: 'submit' }, 'Queue training'), ' ', status);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const f = new FormData(form);
    const body = {
      dataset_id: f.get('dataset_id'), model: f.get('model'), preset: f.get('preset'), epochs: +f.get('epochs'),
      lr: +f.get('lr'), seed: +f.get('seed'), patience: +f.get('patience'),
      after: ['eval', 'report', ...(f.get('export') ? ['export'] : [])],
    };
    status.textContent = 'queueing…';
    try {
      const res = await postJSON('/api/runs', body);
      status.textContent = `queued ${res.run.id}`;
      onCreated(res.run.id);
    } catch (e) {
      status.textContent = `failed: ${e.message}`;
    }
  });
  return form;
}

export async function mount(root, ctx) {
  const style = el('style', {}, STYLE);
  document.head.append(style);
  const runsBox = el('div');
  const jobsBox = el('div');
  const compareBox = el('div');
  const selected = new Set();
  const compareBtn = el('button', { type: 'button', onclick: () => compare() }, 'Compare selected');
  root.append(el('div', { class: 'lab' },
    el('h1', {}, 'Runs'),
    el('section', {}, el('h2', {}, 'New run'), newRunForm(await datasetOptions(), (id) => ctx.navigate('run', { id }))),
    el('section', {}, el('h2', {}, 'Runs'), runsBox, compareBtn),
    el('section', {}, compareBox),
    el('section', {}, el('h2', {}, 'Job queue'), jobsBox)));

  async function compare() {
    if (!selected.size) return;
    const ids = [...selected].join(',');
    const res = await getJSON(`/api/runs/compare?ids=${encodeURIComponent(ids)}`);
    const fmtRow = (r) => r.map((v) => (typeof v === 'number' ? num(v) : v));
    compareBox.replaceChildren(el('h2', {}, 'Comparison'),
      el('h3', {}, 'Test metrics (Table 2)'), table(res.table2.headers, res.table2.rows.map(fmtRow)),
      el('h3', {}, 'Ablation (Table 3)'), table(res.table3.headers, res.table3.rows.map(fmtRow)),
      ...Object.entries(res.notes || {}).map(([run, notes]) => el('p', { class: 'muted' }, `${run}: ${notes.join(' ')}`)),
      el('a', { href: `/api/runs/compare.html?ids=${encodeURIComponent(ids)}`, target: '_blank' }, 'Comparison as HTML'));
  }

  async function refresh() {
    try {
      const [runs, jobs] = await Promise.all([getJSON('/api/runs'), getJSON('/api/jobs?limit=20')]);
      runsBox.replaceChildren(runs.length ? table(
        ['', 'run', 'model', 'dataset', 'status', 'epochs', 'best val', 'MAE', 'RMSE', 'VS (R²)', 'inference ms (mean)'],
        runs.map((r) => {
          const box = el('input', { type: 'checkbox', onchange: (e) => (e.target.checked ? selected.add(r.id) : selected.delete(r.id)) });
          box.checked = selected.has(r.id);
          const m = r.metrics && r.metrics.both;
          return [box, el('a', { href: `#/run?id=${encodeURIComponent(r.id)}` }, r.id), r.model, r.dataset_id, r.status,
            `${r.epochs_done}/${r.config.epochs}`, num(r.best_val_loss), m ? num(m.mae) : '–', m ? num(m.rmse) : '–',
            // VS is R²; a run scored before that (scoring version 1) shows "rescore" until evaluated again
            m ? (m.vs_r2 === undefined ? 'rescore' : num(m.vs_r2, 3)) : '–', r.metrics ? num(r.metrics.inference_ms ?? r.metrics.inference_median_ms, 3) : '–'];
        })) : el('p', { class: 'muted' }, 'No runs yet.'));
      jobsBox.replaceChildren(jobs.length ? table(['job', 'kind', 'run', 'status', 'progress', ''],
        jobs.map((j) => [j.id, j.kind, j.run_id || '–', j.status,
          j.progress ? (j.progress.type === 'step' ? `epoch ${j.progress.epoch + 1}, loss ${num(j.progress.loss, 3)}` : j.progress.type) : '–',
          ['queued', 'running'].includes(j.status)
            ? el('button', { type: 'button', onclick: async () => { await postJSON(`/api/jobs/${j.id}/cancel`); refresh(); } }, 'Cancel')
            : '']))
        : el('p', { class: 'muted' }, 'No jobs.'));
    } catch (e) {
      runsBox.replaceChildren(el('p', { class: 'error' }, `Cannot load runs: ${e.message}`));
    }
  }

  await refresh();
  const timer = setInterval(refresh, 3000);
  return () => { clearInterval(timer); style.remove(); };
}
