// The Runs page: every training run with its status and test metrics, a form to start a new
// run (queued as a job) on one of the built datasets, the job queue, and the runs you tick
// compared on the Compare page (the paper's Tables 2 and 3 and overlaid figures).
// Data: GET /api/runs, /api/jobs, /api/datasets.
import { getJSON, postJSON } from '../api.js';
import { el } from '../format.js';
import { num, table } from '../lab.js';

async function datasetList() {
  try {
    const list = await getJSON('/api/datasets');
    return Array.isArray(list) ? list : list.datasets || [];
  } catch (e) {
    return [];
  }
}

function datasetField(datasets) {
  if (!datasets.length) {
    return el('span', { id: 'run-no-datasets' }, 'no dataset yet: ', el('a', { href: '#/datasets' }, 'build one on the Datasets page'));
  }
  return el('select', { name: 'dataset_id', id: 'run-dataset' }, datasets.map((d) => el('option', { value: d.id },
    `${d.id}${d.name ? ` · ${d.name}` : ''} · ${d.frames} frames${d.counts && d.counts.train !== undefined
      ? ` (train ${d.counts.train}, val ${d.counts.val}, test ${d.counts.test})` : ''}`)));
}

function newRunForm(datasets, onCreated) {
  const status = el('span', { class: 'muted', role: 'status' });
  const field = (label, input) => el('label', {}, `${label} `, input);
  const form = el('form', { id: 'new-run' },
    el('label', {}, 'Dataset ', datasetField(datasets)),
    field('Model', el('select', { name: 'model' }, el('option', { value: 'netconemb' }, 'NetConEmb'), el('option', { value: 'netgated' }, 'NetGated'))),
    field('Size', el('select', { name: 'preset' }, el('option', { value: 'paper' }, 'paper'), el('option', { value: 'tiny' }, 'tiny (smoke test)'))),
    field('Epochs', el('input', { name: 'epochs', type: 'number', value: 200, min: 1 })),
    field('lr', el('input', { name: 'lr', type: 'number', value: 0.0001, step: 'any', min: 0 })),
    field('Seed', el('input', { name: 'seed', type: 'number', value: 0 })),
    field('Early stop patience', el('input', { name: 'patience', type: 'number', value: 0, min: 0 })),
    el('fieldset', { id: 'run-augment' }, el('legend', {}, 'Augment (training only)'),
      field('mirror', el('input', { name: 'augment', value: 'mirror', type: 'checkbox',
        title: 'flip colour and depth left-right and negate the label, for half the samples' })),
      field('photometric', el('input', { name: 'augment', value: 'photometric', type: 'checkbox',
        title: 'random colour gain and offset per sample' }))),
    field('then export', el('input', { name: 'export', type: 'checkbox' })),
    el('button', { type: 'submit', disabled: !datasets.length }, 'Queue training'), ' ', status);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const f = new FormData(form);
    const body = {
      dataset_id: f.get('dataset_id'), model: f.get('model'), preset: f.get('preset'), epochs: +f.get('epochs'),
      lr: +f.get('lr'), seed: +f.get('seed'), patience: +f.get('patience'), augment: f.getAll('augment'),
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

// A job's last progress event: training's epoch and loss; a bar with counts where the job says
// how far it is (dataset builds, closed-loop episodes, DAgger iterations); else its phase.
function jobProgress(j) {
  const p = j.progress;
  if (!p) return '–';
  if (p.type === 'step') return `epoch ${p.epoch + 1}, loss ${num(p.loss, 3)}`;
  const what = p.phase || p.type || '';
  if (Number.isFinite(p.done) && Number.isFinite(p.total) && p.total > 0) {
    return el('span', {}, el('progress', { max: p.total, value: p.done, 'aria-label': `job ${j.id} progress` }),
      ` ${p.done}/${p.total} ${what}`);
  }
  return what || '–';
}

export async function mount(root, ctx) {
  const runsBox = el('div');
  const jobsBox = el('div');
  const selected = new Set();
  const compareBtn = el('button', { type: 'button', id: 'compare-selected', disabled: true,
    onclick: () => ctx.navigate('compare', { ids: [...selected].join(',') }) }, 'Compare selected');
  const pick = (id, on) => { if (on) selected.add(id); else selected.delete(id); compareBtn.disabled = !selected.size; };
  root.append(el('div', { class: 'lab' },
    el('h1', {}, 'Runs'),
    el('section', {}, el('h2', {}, 'New run'), newRunForm(await datasetList(), (id) => ctx.navigate('run', { id }))),
    el('section', {}, el('h2', {}, 'Runs'), runsBox, compareBtn),
    el('section', {}, el('h2', {}, 'Job queue'), jobsBox)));

  async function refresh() {
    try {
      const [runs, jobs] = await Promise.all([getJSON('/api/runs'), getJSON('/api/jobs?limit=20')]);
      runsBox.replaceChildren(runs.length ? table(
        ['', 'run', 'model', 'dataset', 'status', 'epochs', 'best val', 'MAE', 'RMSE', 'VS (R²)', 'inference ms (mean)'],
        runs.map((r) => {
          const box = el('input', { type: 'checkbox', 'aria-label': `select ${r.id}`, onchange: (e) => pick(r.id, e.target.checked) });
          box.checked = selected.has(r.id);
          const m = r.metrics && r.metrics.both;
          return [box, el('a', { href: `#/run?id=${encodeURIComponent(r.id)}` }, r.id), r.model, r.dataset_id, r.status,
            `${r.epochs_done}/${r.config.epochs}`, num(r.best_val_loss), m ? num(m.mae) : '–', m ? num(m.rmse) : '–',
            // VS is R²; a run scored before that (scoring version 1) shows "rescore" until evaluated again
            m ? (m.vs_r2 === undefined ? 'rescore' : num(m.vs_r2, 3)) : '–', r.metrics ? num(r.metrics.inference_ms ?? r.metrics.inference_median_ms, 3) : '–'];
        })) : el('p', { class: 'muted' }, 'No runs yet.'));
      jobsBox.replaceChildren(jobs.length ? table(['job', 'kind', 'run', 'status', 'progress', ''],
        jobs.map((j) => [j.id, j.kind, j.run_id || '–', j.status,
          jobProgress(j),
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
  return () => clearInterval(timer);
}
