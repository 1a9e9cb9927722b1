// The "Import" panel of the Sessions page: the MCAP files waiting in the data directory's
// imports/ folder, each with an Import button. The server reads imports only from that folder
// (a login must not be a way to read the server's disk), so files get there by scp, a share or
// a USB stick; ROS 2 bags may need their topics named, which the optional fields do.
import { getJSON, postJSON } from './api.js';
import { el, bytes } from './format.js';

const POLL_MS = 400;
const TOPICS = [['color_topic', 'color topic'], ['depth_topic', 'depth topic'], ['cmd_topic', 'cmd topic']];

/** The panel; ``onImported(result)`` runs after each import that made a session. */
export function importPanel(onImported) {
  const folder = el('code', { id: 'imports-folder' });
  const list = el('tbody');
  const status = el('p', { class: 'muted', id: 'import-status', role: 'status' });
  const bar = el('progress', { id: 'import-progress', 'aria-label': 'import progress', hidden: true });
  const topics = TOPICS.map(([key, label]) => el('input', { name: key, placeholder: `${label} (ROS 2 bags)`, size: 22 }));
  const panel = el('details', { class: 'import-panel', id: 'import-panel' },
    el('summary', {}, 'Import files'),
    el('p', { class: 'muted' }, 'Copy MCAP files (steerlab recordings or ROS 2 bags) into ', folder,
      ' on the server; they appear here. The file itself is only read.'),
    el('div', { class: 'cur-toolbar' }, ...topics),
    el('table', { class: 'cur', id: 'imports-table' },
      el('thead', {}, el('tr', {}, el('th', {}, 'file'), el('th', { class: 'num' }, 'size'), el('th', {}, 'modified'), el('th', {}, ''))),
      list),
    bar, status);

  async function run(file, button) {
    const body = { path: file.name };
    for (const input of topics) if (input.value.trim()) body[input.name] = input.value.trim();
    button.disabled = true;
    status.className = 'muted';
    status.textContent = `importing ${file.name}…`;
    bar.hidden = false;
    bar.removeAttribute('value');
    let waiting = true;
    const poll = async () => {
      while (waiting) {
        try {
          const mine = (await getJSON('/api/sessions/imports/progress')).find((p) => p.path === file.name);
          if (waiting && mine) showProgress(file.name, mine);
        } catch { /* the import's own answer reports any failure */ }
        await new Promise((resolve) => setTimeout(resolve, POLL_MS));
      }
    };
    poll();
    try {
      const res = await postJSON('/api/sessions/import', body);
      status.textContent = `${file.name}: session ${res.session_id}, ${res.frames} frames`;
      onImported(res);
    } catch (e) {
      status.className = 'cur-error';
      status.textContent = `${file.name}: ${e.message}`;
    } finally {
      waiting = false;
      bar.hidden = true;
      button.disabled = false;
    }
  }

  /** The phase and counts of an import in flight: a bar when the total is known. */
  function showProgress(name, p) {
    const unit = p.phase === 'reading' ? 'messages read' : p.phase === 'writing' ? 'frames written' : 'starting';
    if (p.total > 0) {
      bar.max = p.total;
      bar.value = p.done;
      status.textContent = `importing ${name}: ${p.done.toLocaleString()} of ${p.total.toLocaleString()} ${unit}`;
    } else {
      bar.removeAttribute('value');
      status.textContent = `importing ${name}: ${p.done.toLocaleString()} ${unit}`;
    }
  }

  async function refresh() {
    try {
      const res = await getJSON('/api/sessions/imports');
      folder.textContent = res.folder;
      list.replaceChildren(...res.files.map((f) => {
        const button = el('button', { class: 'import', 'data-file': f.name }, 'Import');
        button.addEventListener('click', () => run(f, button));
        return el('tr', { 'data-import': f.name }, el('td', {}, el('code', {}, f.name)),
          el('td', { class: 'num' }, bytes(f.bytes)), el('td', {}, new Date(f.modified * 1000).toLocaleString()),
          el('td', {}, button));
      }));
      if (!res.files.length) list.append(el('tr', {}, el('td', { colspan: 4, class: 'muted' }, 'The folder is empty.')));
    } catch (e) {
      status.className = 'cur-error';
      status.textContent = e.message;
    }
  }

  panel.addEventListener('toggle', () => { if (panel.open) refresh(); });
  return { element: panel, refresh };
}
