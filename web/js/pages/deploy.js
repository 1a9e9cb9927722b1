// The Deploy page: push a run's exported model to a robot (with progress), see which model
// each robot drives and has installed, switch a robot to autopilot, and run closed-loop
// evaluations in held-out sim worlds (each in its own process) with their progress, their
// figures shown on the page (rates with 95% intervals, steering levels, every episode; each in
// SVG, PDF and 300 dpi PNG, or all in one zip) and links to their reports.
// Data: /api/deploy/runs, /api/robots, /api/deploy/robots/<id>, /api/deploy/pushes, /api/deploy/closedloop,
// /api/deploy/results/<result>/figures.
import { getJSON, postJSON } from '../api.js';
import { el, bytes } from '../format.js';
import { figureGallery } from '../lab.js';

const STYLE = `.deploy table{border-collapse:collapse;margin:.5em 0}.deploy td,.deploy th{border-bottom:1px solid var(--line);padding:.3rem .6rem;text-align:left}
.deploy th{color:var(--muted);font-weight:600}.deploy section{margin:1.5em 0}.deploy progress{width:14em}
.deploy label{margin-right:1em}.deploy input[type=number]{width:6em}`;

const num = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v) ? '–' : (+v).toPrecision(d));
const dist = (v) => (v && typeof v === 'object' ? `${v.lower_bound ? '≥ ' : ''}${num(v.value)}` : num(v));

function table(headers, rows) {
  return el('table', {}, el('tr', {}, headers.map((h) => el('th', {}, h))),
    rows.map((r) => el('tr', {}, r.map((c) => el('td', {}, c instanceof Node ? c : String(c ?? '–'))))));
}

export async function mount(root, ctx) {
  root.append(el('style', {}, STYLE));
  const page = el('section', { class: 'page deploy' }, el('h1', {}, 'Deploy'));
  const runsBox = el('div', { id: 'deploy-runs' });
  const robotSel = el('select', { id: 'deploy-robot', 'aria-label': 'robot' });
  const pushBox = el('div', { id: 'deploy-pushes' });
  const robotBox = el('div', { id: 'deploy-robot-info' });
  const clForm = el('form', { id: 'closedloop-form' });
  const clBox = el('div', { id: 'closedloop-list' });
  const figBox = el('div', { id: 'closedloop-figures' });
  const status = el('p', { class: 'muted', id: 'deploy-status', role: 'status' });
  page.append(
    el('section', {}, el('h2', {}, 'Robot'), el('label', {}, 'Push to ', robotSel), robotBox),
    el('section', {}, el('h2', {}, 'Exported models'), runsBox, status),
    el('section', {}, el('h2', {}, 'Pushes'), pushBox),
    el('section', {}, el('h2', {}, 'Closed-loop evaluation (sim)'), clForm, clBox),
    el('section', {}, el('h2', {}, 'Closed-loop figures'), figBox));
  root.append(page);

  let runs = [];
  let evaluations = [];
  const picked = new Set();
  let chosen = null; // a result picked with its "figures" button; else the ticked runs' latest
  let shown; // the result whose figures are on the page (null: none; undefined: not drawn yet)

  async function loadRobots() {
    const list = await getJSON('/api/robots').catch(() => []);
    const cur = robotSel.value || ctx.params.get('robot') || (list.find((r) => r.alive) || list[0] || {}).robot_id;
    robotSel.replaceChildren(...list.map((r) => el('option', { value: r.robot_id, selected: r.robot_id === cur },
      `${r.robot_id}${r.alive ? '' : ' (offline)'}`)));
  }

  async function loadRobotInfo() {
    const id = robotSel.value;
    if (!id) { robotBox.replaceChildren(el('p', { class: 'muted' }, 'No robot connected.')); return; }
    const info = await getJSON(`/api/deploy/robots/${encodeURIComponent(id)}`).catch((e) => ({ error: e.message }));
    if (info.error) { robotBox.replaceChildren(el('p', {}, info.error)); return; }
    const ap = info.autopilot;
    const models = (info.store && info.store.models) || [];
    const cur = info.store && info.store.current;
    robotBox.replaceChildren(
      el('p', { id: 'driving-model' }, 'Mode ', el('b', {}, info.mode || '–'), ' · driving model: ',
        el('b', {}, ap ? `${ap.model || ap.name} (${(ap.sha256 || '').slice(0, 12)}…, ${num(ap.hz, 2)} Hz)` : 'none'),
        ' ', el('button', { onclick: () => setMode('autopilot') }, 'Autopilot'),
        ' ', el('button', { onclick: () => setMode('teleop') }, 'Teleop'),
        ' ', el('a', { href: `#drive?robot=${encodeURIComponent(id)}` }, 'Drive page')),
      info.store_error ? el('p', { class: 'muted' }, `model store: ${info.store_error}`)
        : table(['installed model', 'run', 'sha256', 'current'], models.map((m) => [m.name, m.run, `${m.sha256.slice(0, 12)}…`,
          cur && cur.sha256 === m.sha256 ? '✓' : ''])));
  }

  async function setMode(mode) {
    try {
      await postJSON(`/api/deploy/robots/${encodeURIComponent(robotSel.value)}/mode`, { mode });
      status.textContent = `mode: ${mode}`;
    } catch (e) { status.textContent = `mode: ${e.message}`; }
    loadRobotInfo();
  }

  async function push(runId, backend = 'onnx') {
    try {
      await postJSON(`/api/deploy/robots/${encodeURIComponent(robotSel.value)}/push`, { run_id: runId, backend });
      status.textContent = `pushing ${runId} (${backend}) to ${robotSel.value}…`;
    } catch (e) { status.textContent = `push: ${e.message}`; }
    loadPushes();
  }

  // The variants the export measured beside fp32, each pushable once its test MAE is within 1 % of fp32's:
  // int8 fully connected weights (its own file), and model.onnx run by OpenVINO in bf16.
  const VARIANTS = [
    { name: 'int8-fc', backend: 'onnx-int8fc', label: 'int8-FC', attr: 'data-push-int8' },
    { name: 'openvino-bf16', backend: 'openvino-bf16', label: 'OpenVINO bf16', attr: 'data-push-openvino' },
  ];
  const variantOf = (r, name) => (r.variants || {})[name];
  const deployable = (r, name) => Boolean(variantOf(r, name) && variantOf(r, name).deployable);
  function variantCell(r, name) {
    const v = variantOf(r, name);
    if (!v) return '–';
    const fp = (r.variants || {}).fp32 || {};
    const delta = v.mae_delta_pct == null ? 'MAE n/a' : `MAE ${v.mae_delta_pct >= 0 ? '+' : ''}${v.mae_delta_pct.toFixed(2)} %`;
    const speed = `${num(v.batch5_ms)} ms vs ${num(fp.batch5_ms)} ms (batch 5)`;
    const ran = v.inference_precision && v.inference_precision !== 'bf16' ? `, ran ${v.inference_precision}` : '';
    return el('span', { title: v.not_deployable_because || '' }, `${delta}, ${speed}${ran}${v.deployable ? '' : ', not deployable'}`);
  }
  const pushButtons = (r) => VARIANTS.filter((v) => deployable(r, v.name))
    .map((v) => el('button', { [v.attr]: r.run_id, onclick: () => push(r.run_id, v.backend) }, `Push ${v.label}`));

  async function loadRuns() {
    runs = await getJSON('/api/deploy/runs').catch(() => []);
    runsBox.replaceChildren(runs.length ? table(['', 'run', 'model', 'params', 'dataset', 'test MAE', 'ONNX size',
      ...VARIANTS.map((v) => `${v.label} variant`), 'closed-loop coll./100 m', ''],
      runs.map((r) => [
        el('input', { type: 'checkbox', 'data-run': r.run_id, checked: picked.has(r.run_id), 'aria-label': `tick ${r.run_id}`,
          onchange: (ev) => {
            if (ev.target.checked) picked.add(r.run_id); else picked.delete(r.run_id);
            chosen = null; showFigures();
          } }),
        r.run_id, r.arch, r.params ? r.params.toLocaleString() : '–', r.dataset, num(r.test_mae),
        bytes(r.files['model.onnx']), ...VARIANTS.map((v) => variantCell(r, v.name)),
        r.closed_loop ? el('span', {}, num(r.closed_loop.collisions_per_100m), ' ', r.closed_loop.result
          ? el('button', { 'data-show-result': r.closed_loop.result, onclick: () => showFigures(r.closed_loop.result) }, 'figures')
          : '') : '–',
        el('span', {}, el('button', { 'data-push': r.run_id, onclick: () => push(r.run_id) }, 'Push to robot'), ...pushButtons(r))]))
      : el('p', { class: 'muted' }, 'No exported runs yet: export a run from its page (or steerlab train --then export).'));
  }

  async function loadPushes() {
    const list = await getJSON('/api/deploy/pushes').catch(() => []);
    pushBox.replaceChildren(list.length ? table(['#', 'robot', 'run', 'state', 'progress', 'MB/s', 'note'], list.slice(0, 10).map((p) => [
      p.id, p.robot_id, p.run_id, p.state,
      el('span', {}, el('progress', { max: 1, value: p.fraction }), ` ${bytes(p.sent)} / ${bytes(p.size)}`),
      num(p.mb_per_s), p.error || (p.result && p.result.active ? 'installed and driving' : '')]))
      : el('p', { class: 'muted' }, 'No pushes yet.'));
    return list.some((p) => p.state === 'running');
  }

  clForm.append(
    el('label', {}, 'Suite ', el('select', { name: 'suite', id: 'closedloop-suite' },
      el('option', { value: 'standard' }, 'standard (held out, ~320 m per driver)'), el('option', { value: 'quick' }, 'quick (smoke test)'),
      el('option', { value: '' }, 'custom: episodes, seconds, worlds below'))),
    el('label', {}, 'Episodes ', el('input', { name: 'episodes', type: 'number', value: 5, min: 1 })),
    el('label', {}, 'Seconds ', el('input', { name: 'seconds', type: 'number', value: 60, min: 1 })),
    el('label', {}, 'Worlds ', el('input', { name: 'worlds', placeholder: 'default: training worlds' })),
    // Reference experts that see only the camera's view (and its last 5 s): the teachers of one-frame nets.
    el('label', { title: 'also drive the episodes with experts that see only the camera view, and it plus its last 5 s' },
      el('input', { type: 'checkbox', name: 'camera_experts', id: 'closedloop-camera-experts' }), ' camera-view experts too'),
    el('button', { type: 'submit' }, 'Evaluate ticked runs'));
  clForm.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const f = new FormData(clForm);
    const worlds = String(f.get('worlds') || '').split(',').map((s) => s.trim()).filter(Boolean);
    try {
      await postJSON('/api/deploy/closedloop', { run_ids: [...picked], episodes: +f.get('episodes'), seconds: +f.get('seconds'),
        worlds: worlds.length ? worlds : null, suite: f.get('suite') || null,
        expert_views: f.get('camera_experts') ? ['camera', 'camera-memory'] : [] });
      status.textContent = 'closed-loop evaluation started';
    } catch (e) { status.textContent = `closed loop: ${e.message}`; }
    loadClosedLoop();
  });

  async function loadClosedLoop() {
    const list = await getJSON('/api/deploy/closedloop').catch(() => []);
    const finished = (l) => l.filter((j) => j.result).map((j) => j.id).join();
    const changed = finished(list) !== finished(evaluations);
    evaluations = list;
    clBox.replaceChildren(list.length ? table(['id', 'runs', 'state', 'episodes', 'driver: coll./100 m [95% CI] · MDBI (m)', ''],
      list.slice(0, 10).map((j) => [j.id, (j.request.runs || []).join(', '), j.state,
        j.state === 'running' || j.state === 'queued'
          ? el('span', {}, el('progress', { max: j.total || 1, value: j.done, 'aria-label': `evaluation ${j.id}: episodes driven` }),
            ` ${j.done}/${j.total ?? '?'}`) : `${j.done}/${j.total ?? '?'}`,
        j.summary ? Object.entries(j.summary).map(([n, a]) => `${n}: ${num(a.collisions_per_100m)}`
          + (a.collisions_per_100m_ci ? ` [${num(a.collisions_per_100m_ci.lo)}, ${num(a.collisions_per_100m_ci.hi)}]` : '')
          + ` · ${dist(a.mean_distance_between_interventions_m)}`).join(' | ')
          : (j.log_tail ? j.log_tail.split('\n').slice(-2).join(' ') : ''),
        j.state === 'done' ? el('span', {}, el('a', { href: `/api/deploy/closedloop/${j.id}/report`, target: '_blank' }, 'report'),
          ' ', j.result ? el('button', { 'data-show-result': j.result, onclick: () => showFigures(j.result) }, 'figures') : '') : '']))
      : el('p', { class: 'muted' }, 'No evaluations yet. Tick runs above, then evaluate.'));
    if (changed) { await loadRuns(); showFigures(); } // a finished evaluation: new figures, new rates per run
    return list.some((j) => j.state === 'queued' || j.state === 'running');
  }

  // Which result's figures to show: the one picked, else the latest result of a ticked run
  // (runs are listed newest first), else the newest finished evaluation.
  function wantedResult() {
    if (chosen) return chosen;
    const ticked = runs.find((r) => picked.has(r.run_id) && r.closed_loop && r.closed_loop.result);
    if (ticked) return ticked.closed_loop.result;
    const job = evaluations.find((j) => j.result);
    return job ? job.result : null;
  }

  async function showFigures(pick) {
    if (pick) chosen = pick;
    const want = wantedResult();
    if (want === shown) return;
    shown = want;
    if (!want) {
      figBox.replaceChildren(el('p', { class: 'muted' }, 'No closed-loop figures yet: evaluate runs above; their figures show here.'));
      return;
    }
    let r;
    try {
      r = await getJSON(`/api/deploy/results/${encodeURIComponent(want)}/figures`);
    } catch (e) {
      if (shown === want) figBox.replaceChildren(el('p', { class: 'muted' }, `figures of ${want}: ${e.message}`));
      return;
    }
    if (shown !== want) return; // another choice came while this one loaded
    const gallery = (list) => figureGallery(list, (file) => `/api/deploy/results/${encodeURIComponent(want)}/figure/${
      encodeURIComponent(file)}`, (f) => f.files);
    const episodes = r.figures.filter((f) => f.name.startsWith('episode-'));
    const summary = r.figures.filter((f) => !f.name.startsWith('episode-'));
    figBox.replaceChildren(
      el('p', { id: 'closedloop-figures-of', 'data-result': r.result }, 'Result ', el('b', {}, r.result),
        r.suite ? ` (suite ${r.suite})` : '', `: ${r.drivers.join(', ')} on the same episodes. `,
        r.zip ? el('a', { id: 'closedloop-figures-zip', href: r.zip, download: `closedloop-${r.result}-figures.zip` },
          `Download all ${r.figures.length} figures (zip: SVG, PDF, 300 dpi PNG)`) : '',
        ' · ', el('a', { href: r.report, target: '_blank' }, 'report')),
      gallery(summary),
      episodes.length ? el('details', { id: 'closedloop-episodes' }, el('summary', {}, `Episodes (${episodes.length}), top-down paths`),
        gallery(episodes)) : '');
  }

  robotSel.addEventListener('change', loadRobotInfo);
  await loadRobots();
  await Promise.all([loadRuns(), loadRobotInfo(), loadPushes(), loadClosedLoop()]);
  showFigures();
  const fast = setInterval(async () => { if (await loadPushes()) loadRobotInfo(); }, 500);
  const slow = setInterval(() => { loadClosedLoop(); loadRobots(); loadRobotInfo(); }, 3000);
  return () => { clearInterval(fast); clearInterval(slow); };
}
