// The Run page (#/run?id=RUN): live training curves (loss per step, train/val loss per epoch,
// NetGated's gate weights), throughput and ETA, then the test metrics (Tables 2 and 3, error per
// steering level), the report's plots, downloads, and actions (cancel, resume, eval, report,
// export). Progress comes over WS /ws/runs/{id}/progress, falling back to polling
// GET /api/runs/{id}/progress?offset=N.
import { getJSON, postJSON, wsURL } from '../api.js';
import { el, duration } from '../format.js';
import { lineChart } from '../charts.js';

const STYLE = `.lab table{border-collapse:collapse;margin:.5em 0}.lab td,.lab th{border:1px solid #ccc;padding:3px 8px;text-align:right}
.lab th{background:#f4f4f4}.lab td:first-child,.lab th:first-child{text-align:left}.lab .charts{display:flex;flex-wrap:wrap;gap:1em}
.lab .plots img{max-width:100%;margin:.5em 0}.lab section{margin:1.5em 0}`;

const num = (v, d = 4) => (v === null || v === undefined ? '–' : (+v).toPrecision(d));
const MAX_STEPS = 2000;

function table(headers, rows) {
  return el('table', {}, el('tr', {}, headers.map((h) => el('th', {}, h))),
    rows.map((r) => el('tr', {}, r.map((c) => el('td', {}, String(c ?? '–'))))));
}

export async function mount(root, ctx) {
  const id = ctx.params.get('id');
  if (!id) {
    root.append(el('p', { class: 'error' }, 'No run given: open a run from the Runs page.'));
    return undefined;
  }
  const style = el('style', {}, STYLE);
  document.head.append(style);
  const head = el('div');
  const live = el('p', { class: 'muted' }, 'waiting for progress…');
  const stepChart = lineChart({ title: 'Loss per step', xlabel: 'step', ylabel: 'Huber loss', logY: true });
  const epochChart = lineChart({ title: 'Loss per epoch (Fig. 7)', xlabel: 'epoch', ylabel: 'Huber loss', logY: true });
  const gateChart = lineChart({ title: 'Gate weights, val mean (Fig. 6)', xlabel: 'epoch', ylabel: 'weight' });
  const gateBox = el('div', { hidden: true }, gateChart.svg);
  const results = el('div');
  root.append(el('div', { class: 'lab' }, head, el('section', {}, live, el('div', { class: 'charts' }, stepChart.svg, epochChart.svg, gateBox)), results));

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

  const action = (name, label) => el('button', { type: 'button', onclick: async () => {
    try { await postJSON(`/api/runs/${encodeURIComponent(id)}/${name}`); } catch (e) { alert(e.message); }
    refresh();
  } }, label);

  async function refresh() {
    let run;
    try { run = await getJSON(`/api/runs/${encodeURIComponent(id)}`); } catch (e) {
      head.replaceChildren(el('p', { class: 'error' }, `Cannot load run ${id}: ${e.message}`));
      return;
    }
    const key = JSON.stringify([run.status, run.updated_at, run.files]);
    if (key === lastRunJSON) return;
    lastRunJSON = key;
    const base = `/api/runs/${encodeURIComponent(id)}`;
    const c = run.config;
    head.replaceChildren(el('h1', {}, `Run ${id}`),
      el('p', {}, `${run.model} (${c.preset}) on dataset ${run.dataset_id} · ${c.epochs} epochs · lr ${c.lr} · seed ${c.seed} · `,
        el('strong', {}, run.status), run.note ? ` (${run.note})` : ''),
      el('div', { class: 'toolbar' }, action('cancel', 'Cancel'), action('resume', 'Resume'), action('eval', 'Evaluate'),
        action('report', 'Write report'), action('export', 'Export ONNX + TorchScript'),
        el('a', { href: `${base}/report.html?refresh=true`, download: `${id}-report.html` }, 'Download report'),
        ...['metrics.json', 'metrics.csv', 'export/model.onnx', 'export/model.ts', 'export/model_card.md']
          .filter((f) => run.files.includes(f)).map((f) => el('a', { href: `${base}/files/${f}` }, ` ${f}`))));
    const m = run.metrics_full;
    const t = run.tables;
    const parts = [];
    if (m && t) {
      const fmtRow = (r) => r.map((v) => (typeof v === 'number' ? num(v) : v));
      parts.push(el('h2', {}, 'Test metrics (Table 2)'), ...t.notes.map((n) => el('p', { class: 'muted' }, n)),
        table(t.table2.headers, t.table2.rows.map(fmtRow)));
      if (m.modes.both.quantized_accuracy !== undefined) {
        parts.push(el('p', {}, `Quantized accuracy (prediction rounded to the nearest level): ${num(m.modes.both.quantized_accuracy, 3)}`));
      }
      parts.push(el('h2', {}, 'Ablation (Table 3)'), ...Object.entries(t.ablation_notes).map(([space, note]) => el('p', { class: 'muted' }, `${space}: ${note}`)),
        table(t.table3.headers, t.table3.rows.map(fmtRow)));
      parts.push(el('h2', {}, 'Error per steering level'), table(['level', 'n', 'MAE', 'RMSE', 'bias', 'quantized acc.'],
        m.per_level.map((r) => [r.level.toFixed(1), r.n, num(r.mae, 3), num(r.rmse, 3), num(r.bias, 3), num(r.accuracy, 3)])));
    } else if (run.tables_error) {
      parts.push(el('p', { class: 'error' }, run.tables_error));
    }
    const plots = run.files.filter((f) => f.startsWith('plots/'));
    if (plots.length) {
      parts.push(el('h2', {}, 'Plots'), el('div', { class: 'plots' }, plots.map((f) => el('img', { src: `${base}/files/${f}?v=${encodeURIComponent(run.updated_at)}`, alt: f }))));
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
  const timer = setInterval(refresh, 5000);
  return () => {
    closed = true;
    clearInterval(timer);
    clearTimeout(pollTimer);
    if (ws) { ws.onclose = null; ws.close(); }
    style.remove();
  };
}
