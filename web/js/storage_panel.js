// The Storage panel of the System page: the data directory's disk use per area as one stacked
// bar (recordings, trash, datasets, runs, ... and the filesystem's free space), a table of the
// same figures, and the problems the quick integrity check found, each with the command that
// deals with it. Data: GET /api/system/storage (what `steerlab check` prints); *Check again*
// reloads it. `steerlab check --deep` also reads every recording and dataset byte.
import { getJSON } from './api.js';
import { el, bytes } from './format.js';

const AREA_COLOURS = {
  recordings: '#1f77b4', trash: '#d62728', datasets: '#2ca02c', runs: '#ff7f0e', exports: '#9467bd',
  closedloop: '#8c564b', dagger: '#e377c2', cache: '#7f7f7f', imports: '#bcbd22', jobs: '#17becf',
  tmp: '#aec7e8', catalog: '#98df8a',
};

function bar(report) {
  const areas = Object.entries(report.usage).filter(([, a]) => a.bytes > 0);
  const used = areas.reduce((n, [, a]) => n + a.bytes, 0);
  // The bar spans what this data directory uses plus what is free on its filesystem.
  const span = Math.max(used + report.disk_free, 1);
  const seg = (name, n, colour) => el('span', {
    class: 'seg', title: `${name}: ${bytes(n)}`,
    style: `width:${((100 * n) / span).toFixed(3)}%;background:${colour}`,
  });
  return el('div', { class: 'storage-bar', 'aria-hidden': 'true' },
    ...areas.map(([name, a]) => seg(name, a.bytes, AREA_COLOURS[name] || '#444')),
    seg('free', report.disk_free, 'var(--line)'));
}

function table(report) {
  const rows = Object.entries(report.usage).filter(([, a]) => a.files > 0).map(([name, a]) => el('tr', { 'data-area': name },
    el('td', {}, el('span', { class: 'swatch', style: `background:${AREA_COLOURS[name] || '#444'}` }), ` ${name}`),
    el('td', { class: 'num' }, bytes(a.bytes)), el('td', { class: 'num' }, String(a.files))));
  rows.push(el('tr', { 'data-area': 'free' }, el('td', {}, el('span', { class: 'swatch', style: 'background:var(--line)' }), ' free on the filesystem'),
    el('td', { class: 'num' }, bytes(report.disk_free)), el('td', {}, '')));
  return el('table', { class: 'storage-table' },
    el('thead', {}, el('tr', {}, el('th', {}, 'area'), el('th', {}, 'size'), el('th', {}, 'files'))),
    el('tbody', {}, ...rows));
}

function problems(report) {
  const c = report.checked;
  const what = `${c.sessions} sessions, ${c.datasets} datasets and ${c.runs} runs checked against their files`;
  if (report.ok) return el('p', { id: 'storage-ok', class: 'muted' }, `${what}: no problems (a quick check).`);
  return el('div', { id: 'storage-problems' },
    el('p', { class: 'error' }, `${what}: ${report.problems.length} problem${report.problems.length === 1 ? '' : 's'}.`),
    el('ul', {}, ...report.problems.map((p) => el('li', { 'data-kind': p.kind },
      el('strong', {}, `${p.kind} `), el('code', {}, p.subject), `: ${p.detail}. `, el('span', { class: 'muted' }, p.fix)))));
}

/** The panel; it loads once, and again on *Check again*. */
export function storagePanel() {
  const body = el('div', {}, el('p', { class: 'muted' }, 'Checking the data directory…'));
  const again = el('button', { type: 'button', id: 'storage-again' }, 'Check again');
  const head = el('p', { id: 'storage-summary' });
  async function load() {
    again.disabled = true;
    try {
      const r = await getJSON('/api/system/storage');
      const used = Object.values(r.usage).reduce((n, a) => n + a.bytes, 0);
      head.textContent = `${r.root}: ${bytes(used)} in use, ${bytes(r.disk_free)} free of ${bytes(r.disk_total)}.`;
      body.replaceChildren(bar(r), table(r), problems(r));
    } catch (e) {
      body.replaceChildren(el('p', { class: 'error' }, `cannot check the data directory: ${e.message}`));
    } finally {
      again.disabled = false;
    }
  }
  again.addEventListener('click', load);
  load();
  return el('section', { class: 'storage', id: 'storage' }, el('h2', {}, 'Storage'), head, body, again);
}
