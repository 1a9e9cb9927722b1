// The Datasets page (#/datasets?sessions=a,b): build a dataset from sessions (split mode, seed,
// block length, latency shift with its effect on the label distribution), follow the build
// job's progress, and list, inspect, export and delete the datasets built (an export is a job
// too, shown with a bar of frames done of total; a deletion the server refuses, because runs or
// jobs use the dataset, shows the server's reason).
import { getJSON, postJSON, deleteJSON } from '../api.js';
import { el } from '../format.js';
import { labelBars } from '../labelbars.js';
import { levelKeys } from '../steering.js';
import { useCurateStyle } from '../curate_style.js';

export async function mount(root, ctx) {
  useCurateStyle();
  const keys = await levelKeys();
  const preselected = new Set((ctx.params.get('sessions') || '').split(',').filter(Boolean));
  const error = el('p', { class: 'cur-error', role: 'alert', id: 'dataset-error' });
  const pick = el('div', { class: 'sessions-pick', id: 'dataset-sessions' });
  const name = el('input', { id: 'ds-name', placeholder: 'name (optional)' });
  const split = el('select', { id: 'ds-split' }, el('option', { value: 'block' }, 'block split (no leakage)'),
    el('option', { value: 'random' }, 'random split (the paper)'));
  const label = el('select', { id: 'ds-label' }, el('option', { value: 'applied' }, 'applied command'),
    el('option', { value: 'expert' }, 'expert action (sim sessions: DAgger)'));
  const seed = el('input', { id: 'ds-seed', type: 'number', value: 0, style: 'width:5rem' });
  const blockS = el('input', { id: 'ds-block', type: 'number', value: 3, min: 0.5, step: 0.5, style: 'width:5rem' });
  // Empty means auto: each session's own response lag (its driver's reaction time plus a tick).
  const shift = el('input', { id: 'ds-shift', type: 'number', value: '', placeholder: 'auto', min: 0, max: 2000, step: 10, style: 'width:6rem' });
  const shiftValue = () => (shift.value === '' ? null : Number(shift.value));
  const preview = el('div', { id: 'ds-preview' });
  const buildBtn = el('button', { id: 'ds-build' }, 'Build');
  const progress = el('div', { id: 'ds-progress' });
  const list = el('tbody');
  const detail = el('div', { id: 'ds-detail' });
  const listError = el('p', { class: 'cur-error', role: 'alert', id: 'datasets-error' });
  const listStatus = el('p', { class: 'muted', role: 'status', id: 'datasets-status' });
  let pollTimer = 0;
  const exportTimers = new Set();
  let alive = true;

  const chosen = () => [...pick.querySelectorAll('input:checked')].map((c) => c.value);

  async function showPreview() {
    const ids = chosen();
    preview.replaceChildren();
    if (!ids.length) { preview.append(el('p', { class: 'muted' }, 'Pick sessions to see the labels.')); return; }
    try {
      const r = await postJSON('/api/datasets/preview', { sessions: ids, latency_shift_ms: shiftValue() });
      preview.append(labelBars(keys, r.before, { after: r.after, width: 280, height: 60, labels: true }),
        el('p', { class: 'muted', id: 'ds-preview-text' }, `${r.frames_after} frames after edits`
          + `${r.shift_ms ? ` and ${r.shift_ms === 'auto' ? 'the automatic per-session' : `a ${shiftText(r.shift_ms)}`} shift`
            + ` (${r.changed} labels change, ${r.dropped} dropped at the ends)` : ''}`
          + ' · blue: at capture, green: shifted'));
    } catch (e) { preview.append(el('p', { class: 'error' }, e.message)); }
  }

  async function loadSessions() {
    const sessions = await getJSON('/api/sessions?sort=started_at&desc=true');
    pick.replaceChildren(...sessions.filter((s) => s.status !== 'recording').map((s) => {
      const box = el('input', { type: 'checkbox', value: s.id, checked: preselected.has(s.id) });
      box.addEventListener('change', showPreview);
      return el('label', {}, box, el('code', {}, s.id), el('span', { class: 'muted' }, `${s.frames} frames${s.edits ? `, ${s.edits} edits` : ''}`));
    }));
    if (!sessions.length) pick.append(el('p', { class: 'muted' }, 'No sessions yet.'));
  }

  function showDetail(d) {
    const c = d.card;
    const dist = c.label_distribution;
    detail.replaceChildren(el('div', { class: 'cur-panel', 'data-dataset': d.id },
      el('h2', {}, `${d.id} ${d.name ? `· ${d.name}` : ''}`),
      el('p', { class: 'muted' }, `hash ${d.hash.slice(0, 16)}… · ${c.counts.total} frames (train ${c.counts.train}, val ${c.counts.val},`
        + ` test ${c.counts.test}) · ${c.split.mode} split, seed ${c.split.seed}${c.split.mode === 'block' ? `, ${c.split.block_s} s blocks` : ''}`
        + ` · latency shift ${shiftText(c.latency_shift_ms)} · ${c.label === 'expert' ? 'expert labels' : 'applied labels'} · built ${new Date(c.created_at).toLocaleString()}`
        + (c.build && c.build.frames_per_s ? ` at ${c.build.frames_per_s} frames/s` : '')),
      el('div', { style: 'display:flex;gap:1rem;flex-wrap:wrap' },
        ...['train', 'val', 'test'].map((k) => el('div', {}, el('div', { class: 'muted' }, k),
          labelBars(keys, dist[k], { width: 160, height: 40, labels: true })))),
      el('p', { class: 'muted' }, `rgb mean ${c.stats.rgb_mean.map((x) => x.toFixed(1)).join(', ')} · std `
        + `${c.stats.rgb_std.map((x) => x.toFixed(1)).join(', ')} · depth ${c.stats.depth_mean.toFixed(0)} ± ${c.stats.depth_std.toFixed(0)} mm`),
      el('ul', {}, ...c.sessions.map((s) => el('li', {}, el('a', { href: `#/session?id=${s.id}` }, s.id),
        ` ${s.frames} of ${s.recorded_frames} frames, ${s.edits.length} edits`))),
      el('div', { class: 'cur-toolbar' },
        ...['lerobot', 'numpy'].map((fmt) => el('button', { class: `export-${fmt}`, onclick: async (ev) => {
          const button = ev.target;
          const out = button.parentElement.querySelector('.export-out');
          button.disabled = true;
          out.replaceChildren('queueing the export…');
          try {
            const r = await postJSON(`/api/datasets/${d.id}/export`, { format: fmt });
            if (r.job) await followExport(r.job.id, fmt, out);
            else out.replaceChildren(`${fmt}: ${r.path} (already exported)`);
          } catch (e) { out.replaceChildren(e.message); }
          button.disabled = false;
        } }, fmt === 'lerobot' ? 'Export LeRobot v3' : 'Export NumPy/PNG')),
        el('span', { class: 'export-out muted', role: 'status' }))));
  }

  // Follow an export job (kind dataset_export) until it ends, with a bar of frames (or, for
  // LeRobot, images) done of total; then its folder, or why it failed.
  async function followExport(jobId, fmt, out) {
    while (alive) {
      const j = await getJSON(`/api/datasets/jobs/${jobId}`);
      if (j.status === 'done') { out.replaceChildren(`${fmt}: ${j.path}`); return; }
      if (j.status === 'failed' || j.status === 'cancelled') {
        out.replaceChildren(`${fmt} export ${j.status}${j.error ? `: ${j.error.split('\n').pop()}` : ''}`);
        return;
      }
      out.replaceChildren(jobBar(j, `${fmt} export`));
      await new Promise((resolve) => { exportTimers.add(setTimeout(resolve, 300)); });
    }
  }

  async function loadList() {
    const rows = await getJSON('/api/datasets');
    list.replaceChildren(...rows.map((d) => {
      const tr = el('tr', { class: 'row', 'data-dataset': d.id },
        el('td', {}, el('code', {}, d.id)), el('td', {}, d.name || ''), el('td', { class: 'num' }, String(d.frames)),
        el('td', {}, `${d.split.mode || ''}`), el('td', { class: 'num' }, shiftText(d.latency_shift_ms)),
        el('td', {}, el('code', {}, d.hash.slice(0, 12))), el('td', { class: 'num' }, String(d.sessions.length)),
        el('td', {}, el('button', { class: 'delete', 'aria-label': `delete ${d.id}`,
          title: (d.runs || []).length ? `used by ${d.runs.length} run${d.runs.length > 1 ? 's' : ''}` : 'used by no run', onclick: (ev) => {
          ev.stopPropagation();
          remove(d, ev.target);
        } }, 'Delete')));
      tr.addEventListener('click', async () => showDetail(await getJSON(`/api/datasets/${d.id}`)));
      return tr;
    }));
    if (!rows.length) list.append(el('tr', {}, el('td', { colspan: 8, class: 'muted' }, 'No datasets yet.')));
  }

  // Delete a dataset after a confirm(). One that runs use is deleted only when forced, so the
  // confirm names those runs and what they lose; the server still refuses (409) while a job needs
  // the dataset, and its reason, which names the jobs, is shown above the table.
  async function remove(d, button) {
    listError.textContent = '';
    listStatus.textContent = '';
    const runs = d.runs || [];
    const shown = runs.slice(0, 5).join(', ') + (runs.length > 5 ? ` and ${runs.length - 5} more` : '');
    const usedBy = runs.length
      ? ` It is used by run${runs.length > 1 ? 's' : ''} ${shown}: they stay, but cannot be retrained or evaluated on it.`
      : '';
    if (!window.confirm(`Delete dataset ${d.id}${d.name ? ` (${d.name})` : ''}? Its ${d.frames} frames and its card`
      + ` are removed from disk; the recordings it was built from stay.${usedBy}`)) return;
    button.disabled = true;
    try {
      await deleteJSON(`/api/datasets/${encodeURIComponent(d.id)}${runs.length ? '?force=true' : ''}`);
      if (detail.querySelector(`[data-dataset="${CSS.escape(d.id)}"]`)) detail.replaceChildren();
      listStatus.textContent = `Deleted ${d.id}.`;
      await loadList();
    } catch (e) {
      listError.textContent = e.message;
      button.disabled = false;
    }
  }

  async function poll(jobId) {
    if (!alive) return;
    try {
      const j = await getJSON(`/api/datasets/jobs/${jobId}`);
      progress.replaceChildren(jobBar(j, 'build', 'ds-job-status'));
      if (j.status === 'done') {
        buildBtn.disabled = false;
        await loadList();
        if (j.dataset_id) showDetail(await getJSON(`/api/datasets/${j.dataset_id}`));
        return;
      }
      if (j.status === 'failed' || j.status === 'cancelled') { buildBtn.disabled = false; return; }
    } catch (e) { error.textContent = e.message; }
    pollTimer = setTimeout(() => poll(jobId), 300);
  }

  buildBtn.addEventListener('click', async () => {
    error.textContent = '';
    try {
      const job = await postJSON('/api/datasets', { sessions: chosen(), name: name.value, split: split.value,
        seed: Number(seed.value) || 0, block_s: Number(blockS.value) || 3, latency_shift_ms: shiftValue(),
        label: label.value });
      buildBtn.disabled = true;
      poll(job.id);
    } catch (e) { error.textContent = e.message; }
  });
  shift.addEventListener('change', showPreview);

  root.append(el('section', { class: 'page datasets-page' },
    el('h1', {}, 'Datasets'),
    el('div', { class: 'cur-grid' },
      el('div', { class: 'cur-panel cur-form' }, el('h2', {}, 'Build a dataset'), pick,
        el('label', {}, 'name ', name), el('label', {}, 'split ', split, ' seed ', seed),
        el('label', {}, 'block length ', blockS, ' s'), el('label', {}, 'latency shift ', shift, ' ms'),
        el('label', {}, 'labels ', label),
        buildBtn, progress, error),
      el('div', { class: 'cur-panel' }, el('h2', {}, 'Labels'), preview)),
    listError, listStatus,
    el('table', { class: 'cur', id: 'datasets-table', style: 'margin-top:1rem' },
      el('thead', {}, el('tr', {}, ...['id', 'name', 'frames', 'split', 'shift', 'hash', 'sessions', 'actions'].map((h) => el('th', {}, h)))), list),
    detail));
  try {
    await Promise.all([loadSessions(), loadList()]);
    await showPreview();
  } catch (e) { error.textContent = e.message; }
  return () => { alive = false; clearTimeout(pollTimer); exportTimers.forEach(clearTimeout); };
}

/** A dataset job's progress as the Runs page shows a job's: a bar with done/total and the unit. */
function jobBar(j, what, id = null) {
  const counts = j.total ? ` · ${j.done}/${j.total} ${j.unit}` : '';
  return el('span', { class: 'job-bar', 'data-job': j.id },
    el('progress', { max: j.total || 1, value: j.done || 0, 'aria-label': `${what} progress` }),
    el('span', { class: 'muted', ...(id ? { id } : {}), 'data-status': j.status }, ` ${what} ${j.status}${counts}${j.error ? ` · ${j.error}` : ''}`));
}

/** A dataset's latency shift for display: "400 ms", or "auto" (each session its own). */
function shiftText(v) {
  return typeof v === 'number' ? `${v} ms` : String(v ?? 'auto');
}
