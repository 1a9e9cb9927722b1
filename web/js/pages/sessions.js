// The Sessions page (#/sessions): every recorded session with date, robot, world, duration,
// frames, size, a histogram of its steering labels, a recovered flag and a thumbnail. Search,
// sort, open the viewer, move to the trash, restore or delete for good, pick sessions for a dataset, and import
// files from the server's imports/ folder.
import { getJSON, postJSON, deleteJSON } from '../api.js';
import { el, bytes, duration } from '../format.js';
import { labelBars } from '../labelbars.js';
import { levelKeys } from '../steering.js';
import { useCurateStyle } from '../curate_style.js';
import { importPanel } from '../import_panel.js';

const COLUMNS = [
  ['', null], ['session', 'id'], ['started', 'started_at'], ['robot', 'robot_id'], ['world', 'world'],
  ['duration', 'duration_s'], ['frames', 'frames'], ['size', 'bytes'], ['labels', null], ['', null],
];

export async function mount(root, ctx) {
  useCurateStyle();
  const keys = await levelKeys();
  const state = {
    q: ctx.params.get('q') || '', sort: ctx.params.get('sort') || 'started_at', desc: ctx.params.get('desc') !== '0',
    trash: ctx.params.get('trash') === '1', picked: new Set(),
  };
  const search = el('input', { type: 'search', id: 'session-search', placeholder: 'search id, robot, world, operator, suite…', value: state.q,
    style: 'min-width:18rem' });
  const trashToggle = el('button', { id: 'trash-toggle' });
  const buildBtn = el('button', { id: 'build-selected', disabled: true }, 'Build dataset from selected');
  const count = el('span', { class: 'muted', id: 'session-count' });
  const error = el('p', { class: 'cur-error', role: 'alert' });
  const tbody = el('tbody');
  const head = el('tr', {}, ...COLUMNS.map(([label, key]) => {
    const th = el('th', { class: ['duration_s', 'frames', 'bytes'].includes(key) ? 'num' : '' }, label);
    if (key) th.addEventListener('click', () => { state.desc = state.sort === key ? !state.desc : true; state.sort = key; load(); });
    return th;
  }));
  const table = el('table', { class: 'cur', id: 'sessions-table' }, el('thead', {}, head), tbody);

  function row(s) {
    const open = () => ctx.navigate('session', { id: s.id });
    const pick = el('input', { type: 'checkbox', 'aria-label': `pick ${s.id}`, checked: state.picked.has(s.id) });
    pick.addEventListener('click', (ev) => {
      ev.stopPropagation();
      if (pick.checked) state.picked.add(s.id); else state.picked.delete(s.id);
      buildBtn.disabled = state.picked.size === 0;
    });
    const action = state.trash
      ? el('span', {},
        el('button', { class: 'restore', onclick: (ev) => { ev.stopPropagation(); act(() => postJSON(`/api/sessions/${s.id}/restore`)); } }, 'Restore'),
        ' ',
        el('button', { class: 'purge', title: 'delete for good, to free the disk', 'aria-label': `delete ${s.id} for good`,
          onclick: (ev) => {
            ev.stopPropagation();
            if (!window.confirm(`Delete session ${s.id} for good? Its recording (${bytes(s.bytes)}) is removed from`
              + ' disk and cannot be restored; datasets built from it keep their frames.')) return;
            act(() => postJSON(`/api/sessions/${encodeURIComponent(s.id)}/purge`));
          } }, 'Delete forever'))
      : el('button', { class: 'delete', title: 'move to the trash', onclick: (ev) => {
        ev.stopPropagation();
        act(() => deleteJSON(`/api/sessions/${s.id}`));
      } }, 'Trash');
    const flags = [];
    if (s.recovered) flags.push(el('span', { class: 'flag', title: 'recovered after a crash' }, 'recovered'));
    if (s.status === 'recording') flags.push(el('span', { class: 'flag' }, 'recording'));
    if (s.status === 'failed') flags.push(el('span', { class: 'flag bad' }, 'failed'));
    if (!s.file_exists) flags.push(el('span', { class: 'flag bad', title: 'the recording file is missing' }, 'file missing'));
    if (s.lost) flags.push(el('span', { class: 'flag', title: 'frames lost while recording' }, `${s.lost} lost`));
    if (s.edits) flags.push(el('span', { class: 'muted' }, ` ${s.edits} edit${s.edits === 1 ? '' : 's'}`));
    const tr = el('tr', { class: 'row', 'data-session': s.id },
      el('td', {}, state.trash ? null : pick),
      el('td', {}, el('div', { style: 'display:flex;gap:0.5rem;align-items:center' },
        el('img', { class: 'thumb', loading: 'lazy', alt: '', src: `/api/sessions/${s.id}/thumbnail.jpg` }),
        el('div', {}, el('code', {}, s.id), el('div', {}, ...flags)))),
      el('td', {}, s.started_at ? new Date(s.started_at).toLocaleString() : '–'),
      el('td', {}, s.robot_id), el('td', {}, s.world || '–'),
      el('td', { class: 'num' }, duration(s.duration_s)), el('td', { class: 'num' }, String(s.frames)),
      el('td', { class: 'num' }, bytes(s.bytes)),
      el('td', {}, labelBars(keys, s.label_histogram)),
      el('td', {}, action));
    if (!state.trash) tr.addEventListener('click', open);
    return tr;
  }

  async function act(fn) {
    error.textContent = '';
    try { await fn(); await load(); } catch (e) { error.textContent = e.message; }
  }

  let seq = 0;
  async function load() {
    const my = ++seq;
    const q = new URLSearchParams({ q: state.q, sort: state.sort, desc: state.desc ? 'true' : 'false', deleted: state.trash ? 'true' : 'false' });
    trashToggle.textContent = state.trash ? '← Sessions' : 'Trash';
    try {
      const list = await getJSON(`/api/sessions?${q}`);
      if (my !== seq) return;
      tbody.replaceChildren(...list.map(row));
      count.textContent = `${list.length} ${state.trash ? 'in the trash' : `session${list.length === 1 ? '' : 's'}`}`;
      if (!list.length) tbody.append(el('tr', {}, el('td', { colspan: COLUMNS.length, class: 'muted' },
        state.trash ? 'The trash is empty.' : 'No sessions yet: record one on the Drive page, or import a file above.')));
    } catch (e) {
      error.textContent = e.message;
    }
  }

  let timer = 0;
  search.addEventListener('input', () => { clearTimeout(timer); timer = setTimeout(() => { state.q = search.value; load(); }, 150); });
  trashToggle.addEventListener('click', () => { state.trash = !state.trash; state.picked.clear(); buildBtn.disabled = true; load(); });
  buildBtn.addEventListener('click', () => ctx.navigate('datasets', { sessions: [...state.picked].join(',') }));
  const imports = importPanel(() => load());

  root.append(el('section', { class: 'page sessions-page' },
    el('div', { class: 'cur-toolbar' }, el('h1', { style: 'margin:0' }, 'Sessions'), search, count,
      el('span', { class: 'spacer' }), buildBtn, trashToggle),
    error, imports.element, table));
  await load();
  return () => clearTimeout(timer);
}
