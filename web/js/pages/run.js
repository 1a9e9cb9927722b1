// The Run page (#/run?id=RUN): the run's stage as it happens (queued, training, evaluating,
// writing the report, exporting), live training curves (loss per step, train/val loss per epoch,
// NetGated's gate weights) with throughput and ETA, then the test metrics (Tables 2 and 3, error
// per steering level), the paper figures with their captions, downloads (report, figures zip,
// metrics, exported models), and the actions the run's state allows (cancel, resume, eval,
// report, export, DAgger), the closed-loop figures with 95% intervals and, for a run of a DAgger
// chain, its curve of collisions per 100 m per iteration against the expert and its lineage.
// Tables 3 and the error per steering level have their figures under them.
// Progress comes over WS /ws/runs/{id}/progress, falling back to polling
// GET /api/runs/{id}/progress?offset=N; each stage's start and end refresh the page at once, and
// the page redraws whenever a file it shows changes (GET /api/runs/{id}'s stamp, polled every 3 s).
import { getJSON, postJSON, wsURL } from '../api.js';
import { el, duration } from '../format.js';
import { lineChart } from '../charts.js';
import { num, table, figureGallery } from '../lab.js';

const MAX_STEPS = 2000;
const STAGE = { eval: 'evaluating on the test split…', report: 'writing the report and its figures…', export: 'exporting ONNX + TorchScript…' };
// The run's status while a stage works (set by the job) -> what the page says.
const STATUS_STAGE = { queued: 'queued: waiting for the job queue…', training: 'training…', evaluating: STAGE.eval,
  'writing report': STAGE.report, exporting: STAGE.export };
const ACTIVE = ['queued', 'running'];

const ci = (v, scale = 1) => (v && v.value !== null && Number.isFinite(v.value)
  ? `${(scale * v.value).toFixed(2)} [${(scale * v.lo).toFixed(2)}, ${(scale * v.hi).toFixed(2)}]` : '–');

// "DAgger…": queue automated DAgger from this run (job kind "dagger"); the chain's runs appear on the Runs page.
function daggerForm(id) {
  const iterations = el('input', { id: 'dagger-iterations', type: 'number', value: 3, min: 1, max: 50, style: 'width:4rem' });
  const suite = el('select', { id: 'dagger-suite' }, el('option', { value: 'standard' }, 'standard suite'),
    el('option', { value: 'quick' }, 'quick suite'));
  const rollouts = el('input', { id: 'dagger-rollouts', type: 'number', value: 8, min: 1, max: 100, style: 'width:4rem' });
  const seconds = el('input', { id: 'dagger-seconds', type: 'number', value: 60, min: 1, max: 3600, style: 'width:5rem' });
  const epochs = el('input', { id: 'dagger-epochs', type: 'number', value: 20, min: 1, style: 'width:4rem' });
  // Retraining precision ('' = the run's own) and the runtime the policy drives with (see docs/deploy.md).
  const amp = el('select', { id: 'dagger-amp' }, el('option', { value: '' }, "this run's precision"),
    el('option', { value: 'bf16' }, 'bf16'), el('option', { value: 'off' }, 'fp32'));
  const backend = el('select', { id: 'dagger-backend' }, el('option', { value: 'onnx' }, 'ONNX Runtime fp32'),
    el('option', { value: 'openvino' }, 'OpenVINO bf16'), el('option', { value: 'auto' }, "the model card's runtime"));
  // Frames per second of each roll-out kept in the aggregated dataset (0 = every frame; roll-outs run at 30 Hz).
  const rate = el('input', { id: 'dagger-rate', type: 'number', value: 10, min: 0, max: 1000, style: 'width:4rem' });
  // Recording the suite's episodes as sessions costs about 6 GB per standard suite; the figures are the same without.
  const recordSuites = el('input', { id: 'dagger-record-suites', type: 'checkbox', checked: true });
  // What the roll-outs' expert perceives when it labels and mixes; the suites keep the full view (docs/deploy.md).
  const view = el('select', { id: 'dagger-expert-view' }, el('option', { value: 'full' }, 'the whole world'),
    el('option', { value: 'camera' }, 'only its camera view'),
    el('option', { value: 'camera-memory' }, 'its camera view and the last 5 s of it'));
  // Keep one aggregate on disk at a time: each finished iteration's goes, its card kept to rebuild it.
  const prune = el('input', { id: 'dagger-prune-datasets', type: 'checkbox' });
  const status = el('span', { class: 'muted', id: 'dagger-status' });
  const button = el('button', { type: 'button', id: 'dagger-start', onclick: async () => {
    try {
      const job = await postJSON(`/api/runs/${encodeURIComponent(id)}/dagger`, { iterations: Number(iterations.value),
        suite: suite.value, rollouts: Number(rollouts.value), seconds: Number(seconds.value), epochs: Number(epochs.value),
        amp: amp.value || null, backend: backend.value, dataset_rate_hz: Number(rate.value) || null,
        record_suites: recordSuites.checked, expert_view: view.value, prune_datasets: prune.checked });
      status.textContent = `queued as job ${job.id}`;  // the chain's runs appear on the Runs page as it goes
    } catch (e) { status.textContent = e.message; }
  } }, 'Start DAgger');
  return el('details', { class: 'dagger-form' }, el('summary', {}, 'DAgger (automated, in the sim)'),
    el('p', { class: 'muted' }, 'Roll out this run with β-mixing (β = 0.5, 0.25, …) in training worlds, label every frame with '
      + 'the expert, aggregate, retrain warm-started, and measure each iteration on the suite.'),
    el('label', {}, 'iterations ', iterations), ' ', suite, ' ', el('label', {}, 'roll-outs ', rollouts),
    ' ', el('label', {}, 'of ', seconds, ' s'), ' ', el('label', {}, 'epochs ', epochs), ' ',
    el('label', {}, 'retrain in ', amp), ' ', el('label', {}, 'drive with ', backend), ' ',
    el('label', {}, 'keep ', rate, ' frames/s'), ' ', el('label', {}, recordSuites, ' record the suites\' episodes'), ' ',
    el('label', {}, 'the expert sees ', view), ' ',
    el('label', {}, prune, ' keep only the newest aggregated dataset'), ' ', button, ' ', status);
}

// The evaluation's summary figures (rates with 95% intervals, steering levels), drawn when it ran;
// every episode's figure is on the Deploy page and in the zip.
function closedLoopFigures(result) {
  const base = `/api/deploy/results/${encodeURIComponent(result)}`;
  const box = el('div', { id: 'run-closedloop-figures', 'data-result': result });
  getJSON(`${base}/figures`).then((r) => box.replaceChildren(
    figureGallery(r.figures.filter((f) => !f.name.startsWith('episode-')), (file) => `${base}/figure/${encodeURIComponent(file)}`,
      (f) => f.files),
    el('p', { class: 'toolbar downloads' }, r.zip ? el('a', { href: r.zip, download: `closedloop-${result}-figures.zip` },
      `closed-loop figures (${r.figures.length}, zip)`) : '', el('a', { href: r.report, target: '_blank' }, 'closed-loop report'),
    el('a', { href: '#/deploy' }, 'every episode on the Deploy page'))))
    .catch((e) => box.replaceChildren(el('p', { class: 'muted' }, `closed-loop figures: ${e.message}`)));
  return box;
}

function closedLoopSection(run, base) {
  const parts = [];
  const cl = run.closedloop;
  if (cl && cl.aggregate && cl.aggregate.collisions_per_100m_ci) {
    const a = cl.aggregate;
    const ex = cl.expert || {};
    parts.push(el('h2', {}, `Closed loop (suite ${(cl.suite && cl.suite.tag) || 'custom'})`),
      table(['figure (95% CI)', 'this run', 'expert'], [
        ['distance driven (m)', num(a.driving_distance_m, 4), num(ex.driving_distance_m, 4)],
        ['collisions per 100 m', ci(a.collisions_per_100m_ci), ci(ex.collisions_per_100m_ci)],
        ['interventions per 100 m', ci(a.interventions_per_100m_ci), ci(ex.interventions_per_100m_ci)],
        ['collision-free episodes (%)', ci(a.collision_free_share_ci, 100), ci(ex.collision_free_share_ci, 100)]]));
    if (cl.result) parts.push(closedLoopFigures(cl.result));
  }
  const d = run.dagger;
  if (d) {
    parts.push(el('h2', {}, `DAgger ${d.id}`),
      el('img', { id: 'dagger-curve', src: `${base}/dagger.svg?v=${encodeURIComponent(run.updated_at)}`, alt: 'DAgger curve' }),
      table(['iteration', 'run', 'β', 'distance (m)', 'collisions / 100 m', 'interventions / 100 m'],
        d.curve.map((p) => [p.iteration, p.run, p.beta === null ? '–' : p.beta.toFixed(3), num(p.distance_m, 4),
          ci(p.collisions_per_100m), ci(p.interventions_per_100m)])),
      el('p', { class: 'muted' }, `expert on the same episodes: ${ci(d.expert && d.expert.collisions_per_100m)} collisions per 100 m`));
  }
  if (run.lineage) {
    const l = run.lineage;
    parts.push(el('p', { class: 'muted', id: 'run-lineage' }, `DAgger ${l.dagger} iteration ${l.iteration}: from run ${l.parent_run}, `
      + `β ${l.beta}, dataset ${l.dataset}, ${l.sessions.length} new roll-out session(s), ${l.aggregated_sessions.length} session(s) in all`));
  }
  return parts;
}

/** Which actions the run's state allows: {cancel, resume, eval, report, export} -> enabled. */
export function allowedActions(run) {
  const busy = run.jobs.some((j) => ACTIVE.includes(j.status));
  const checkpoint = run.files.includes('best.pt') || run.files.includes('last.pt');
  const complete = run.epochs_done >= run.config.epochs || (run.note || '').includes('early stopped');
  return {
    cancel: busy,
    resume: !busy && !complete && ['stopped', 'cancelled', 'failed', 'created'].includes(run.status),
    eval: !busy && checkpoint,
    report: !busy && run.files.includes('config.json'),
    export: !busy && checkpoint,
  };
}

export async function mount(root, ctx) {
  const id = ctx.params.get('id');
  if (!id) {
    root.append(el('p', { class: 'error' }, 'No run given: open a run from the Runs page.'));
    return undefined;
  }
  const head = el('div');
  const stage = el('p', { id: 'run-stage', role: 'status', class: 'stage' });
  const actionError = el('p', { class: 'error', role: 'alert' });
  const live = el('p', { class: 'muted', id: 'run-live' }, 'waiting for progress…');
  const stepChart = lineChart({ title: 'Loss per step', xlabel: 'step', ylabel: 'Huber loss', logY: true });
  const epochChart = lineChart({ title: 'Loss per epoch (Fig. 7)', xlabel: 'epoch', ylabel: 'Huber loss', logY: true });
  const gateChart = lineChart({ title: 'Gate weights, val mean (Fig. 6)', xlabel: 'epoch', ylabel: 'weight' });
  const gateBox = el('div', { hidden: true }, gateChart.svg);
  const results = el('div');
  root.append(el('div', { class: 'lab' }, head, actionError, stage, el('section', {}, live, el('div', { class: 'charts' }, stepChart.svg, epochChart.svg, gateBox)), results));

  const steps = [];
  const epochs = new Map();
  let offset = 0;
  let lastRunJSON = '';

  function onEvents(events) {
    for (const e of events) {
      if (e.type === 'step') {
        steps.push(e);
        if (steps.length > MAX_STEPS) steps.splice(0, steps.length - MAX_STEPS);
        live.textContent = `epoch ${e.epoch + 1} · step ${e.step} · loss ${num(e.loss, 3)} · ${num(e.samples_per_s, 3)} samples/s · `
          + `data ${num(e.data_ms, 2)} ms / compute ${num(e.step_ms, 3)} ms per step · ETA ${duration(e.eta_s)}`;
      } else if (e.type === 'epoch') {
        epochs.set(e.epoch, e);
      } else if (e.type === 'start') {
        live.textContent = `started on ${e.name} (${e.amp}, world ${e.world_size}), ${e.params.toLocaleString()} parameters`;
      } else if (e.type === 'end') {
        live.textContent = `${e.status}: best val ${num(e.best_val_loss)} at epoch ${e.best_epoch + 1}`;
        refresh();
      } else if (e.type === 'phase') {
        stage.textContent = STAGE[e.phase] || e.phase;
        refresh();
      } else if (e.type === 'phase_end') {
        refresh();
      }
    }
    stepChart.update([{ name: 'train', x: steps.map((s) => s.step), y: steps.map((s) => s.loss) }]);
    const ep = [...epochs.values()].sort((a, b) => a.epoch - b.epoch);
    const x = ep.map((e) => e.epoch + 1);
    epochChart.update([{ name: 'train', x, y: ep.map((e) => e.train_loss) }, { name: 'val', x, y: ep.map((e) => e.val_loss), dash: true }]);
    if (ep.some((e) => e.gates)) {
      gateBox.hidden = false;
      gateChart.update([{ name: 'w_rgb', x, y: ep.map((e) => e.gates && e.gates[0]) }, { name: 'w_depth', x, y: ep.map((e) => e.gates && e.gates[1]) }]);
    }
  }

  const action = (name, label, enabled) => el('button', { type: 'button', 'data-action': name, disabled: !enabled, onclick: async (ev) => {
    ev.target.disabled = true;
    actionError.textContent = '';
    try { await postJSON(`/api/runs/${encodeURIComponent(id)}/${name}`); } catch (e) { actionError.textContent = `${label}: ${e.message}`; }
    lastRunJSON = '';
    refresh();
  } }, label);

  async function refresh() {
    let run;
    try { run = await getJSON(`/api/runs/${encodeURIComponent(id)}`); } catch (e) {
      head.replaceChildren(el('p', { class: 'error' }, `Cannot load run ${id}: ${e.message}`));
      return;
    }
    const job = run.jobs.find((j) => ACTIVE.includes(j.status));
    stage.textContent = (job && job.status === 'queued' ? STATUS_STAGE.queued : STATUS_STAGE[run.status])
      || (job ? `${job.kind}…` : '');
    // run.stamp changes with any file the page shows (a later closed-loop evaluation rewriting
    // closedloop.json, a report redrawing its figures), so those redraw without a reload.
    const key = JSON.stringify([run.status, run.updated_at, run.stamp, run.files, run.jobs.map((j) => j.status)]);
    if (key === lastRunJSON) return;
    lastRunJSON = key;
    const base = `/api/runs/${encodeURIComponent(id)}`;
    const c = run.config;
    const can = allowedActions(run);
    head.replaceChildren(el('h1', {}, `Run ${id}`),
      el('p', {}, `${run.model} (${c.preset}) on dataset ${run.dataset_id} · ${c.epochs} epochs · lr ${c.lr} · seed ${c.seed} · `,
        el('strong', { id: 'run-status', 'data-status': run.status }, run.status), run.note ? ` (${run.note})` : ''),
      el('div', { class: 'toolbar', id: 'run-actions' }, action('cancel', 'Cancel', can.cancel), action('resume', 'Resume', can.resume),
        action('eval', 'Evaluate', can.eval), action('report', 'Write report', can.report),
        action('export', 'Export ONNX + TorchScript', can.export)),
      el('div', { class: 'toolbar downloads' }, 'Download: ',
        el('a', { href: `${base}/report.html?refresh=true`, download: `${id}-report.html` }, 'report'),
        run.figures.length ? el('a', { href: `${base}/figures.zip`, download: `${id}-figures.zip`, id: 'figures-zip' },
          'figures (SVG, PDF, PNG 300 dpi)') : null,
        ...['metrics.json', 'metrics.csv', 'export/model.onnx', 'export/model.ts', 'export/model_card.md']
          .filter((f) => run.files.includes(f)).map((f) => el('a', { href: `${base}/files/${f}` }, f))),
      daggerForm(id));
    const m = run.metrics_full;
    const t = run.tables;
    const parts = [];
    const figSrc = (name) => `${base}/files/plots/${name}?v=${encodeURIComponent(run.stamp)}`;
    // The figure of a table (Table 3, the error per steering level), drawn under it.
    const beside = (name) => {
      const f = run.figures.filter((x) => x.name === name);
      return f.length ? [figureGallery(f, figSrc)] : [];
    };
    if (m && t) {
      const fmtRow = (r) => r.map((v) => (typeof v === 'number' ? num(v) : v));
      parts.push(el('h2', {}, 'Test metrics (Table 2)'), ...t.notes.map((n) => el('p', { class: 'muted' }, n)),
        table(t.table2.headers, t.table2.rows.map(fmtRow)));
      if (m.modes.both.quantized_accuracy !== undefined) {
        parts.push(el('p', {}, `Quantized accuracy (prediction rounded to the nearest level): ${num(m.modes.both.quantized_accuracy, 3)}`));
      }
      parts.push(el('h2', {}, 'Ablation (Table 3)'), ...Object.entries(t.ablation_notes).map(([space, note]) => el('p', { class: 'muted' }, `${space}: ${note}`)),
        table(t.table3.headers, t.table3.rows.map(fmtRow)), ...beside('ablation'));
      parts.push(el('h2', {}, 'Error per steering level'), table(['level (rad/s)', 'n', 'MAE (rad/s)', 'RMSE (rad/s)', 'bias (rad/s)', 'quantized acc.'],
        m.per_level.map((r) => [r.level.toFixed(1), r.n, num(r.mae, 3), num(r.rmse, 3), num(r.bias, 3), num(r.accuracy, 3)])),
      ...beside('per-level'));
    } else if (run.tables_error) {
      parts.push(el('p', { class: 'error' }, run.tables_error));
    }
    parts.push(...closedLoopSection(run, base));
    // The DAgger section above shows the chain's live curve; the report's copy stays in the figures zip.
    // So does the closed-loop section its rates (from the evaluation's own figures).
    // The tables' own figures are under their tables (when the tables are shown).
    const drawn = m && t ? ['ablation', 'per-level'] : [];
    const gallery = run.figures.filter((f) => !(run.dagger && f.name === 'dagger-curve')
      && !(run.closedloop && run.closedloop.result && f.name === 'closedloop-rates') && !drawn.includes(f.name));
    if (gallery.length) {
      parts.push(el('h2', {}, 'Figures'), figureGallery(gallery, figSrc));
    }
    results.replaceChildren(...parts);
  }

  let ws = null;
  let pollTimer = null;
  let closed = false;
  async function poll() {
    try {
      const res = await getJSON(`/api/runs/${encodeURIComponent(id)}/progress?offset=${offset}`);
      offset = res.offset;
      if (res.events.length) onEvents(res.events);
    } catch (e) { /* transient; try again */ }
    if (!closed) pollTimer = setTimeout(poll, 1000);
  }
  function connect() {
    try {
      ws = new WebSocket(wsURL(`/ws/runs/${encodeURIComponent(id)}/progress?offset=${offset}`));
    } catch (e) { poll(); return; }
    ws.onmessage = (msg) => { const d = JSON.parse(msg.data); offset = d.offset; onEvents(d.events); };
    ws.onerror = () => { ws.onclose = null; ws.close(); if (!closed) poll(); };
    ws.onclose = () => { if (!closed) poll(); };
  }

  await refresh();
  connect();
  const timer = setInterval(refresh, 3000);
  return () => {
    closed = true;
    clearInterval(timer);
    clearTimeout(pollTimer);
    if (ws) { ws.onclose = null; ws.close(); }
  };
}
