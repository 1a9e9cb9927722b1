// The session viewer (#/session?id=<session id>): color and depth frames straight from the
// MCAP by index, a timeline to scrub (play/pause, speed), steering sent and applied, collision
// and watchdog markers, and non-destructive edits (trim, exclude, relabel) with undo/redo,
// each shown with exactly how many frames it removes or changes. Data: /api/sessions/{id}/...
import { getJSON, postJSON, deleteJSON } from '../api.js';
import { el, bytes } from '../format.js';
import { createTimeline } from '../timeline.js';
import { labelBars } from '../labelbars.js';
import { steering } from '../steering.js';
import { useCurateStyle } from '../curate_style.js';

const SPEEDS = [0.25, 0.5, 1, 2, 4];

function frameLoader(img, urlOf, onShown) {
  // Latest-wins loading: at most one request in flight per image, so scrubbing never queues.
  let inflight = null;
  let wanted = null;
  img.addEventListener('load', () => {
    const shown = inflight;
    inflight = null;
    onShown(shown);
    if (wanted !== null && wanted !== shown) request(wanted);
  });
  img.addEventListener('error', () => { inflight = null; });
  function request(i) {
    wanted = i;
    if (inflight !== null) return;
    inflight = i;
    img.src = urlOf(i);
  }
  return request;
}

export async function mount(root, ctx) {
  useCurateStyle();
  const sid = ctx.params.get('id');
  if (!sid) {
    root.append(el('p', { class: 'error' }, 'No session given. Open one from the Sessions page.'));
    return undefined;
  }
  const base = `/api/sessions/${encodeURIComponent(sid)}`;
  let info;
  let data;
  let steer;
  try {
    [info, data, steer] = await Promise.all([getJSON(base), getJSON(`${base}/timeline`), steering()]);
  } catch (e) {
    root.append(el('h1', {}, 'Session'), el('p', { class: 'error', id: 'session-error' }, e.message));
    return undefined;
  }
  const page = el('section', { class: 'page session-viewer', 'data-session': info.id });
  const error = el('p', { class: 'cur-error', id: 'edit-error', role: 'alert' });
  const summary = el('span', { id: 'edit-summary', class: 'muted' });
  const colorImg = el('img', { id: 'frame-color', alt: 'color frame' });
  const depthImg = el('img', { id: 'frame-depth', alt: 'depth frame' });
  const colorFig = el('figure', {}, colorImg, el('figcaption', {}, 'color (as recorded)'));
  const depthFig = el('figure', {}, depthImg, el('figcaption', {}, 'depth (false color, 0–5 m)'));
  const pos = el('span', { class: 'pos', id: 'frame-pos' });
  const playBtn = el('button', { id: 'play', title: 'play / pause (space)' }, 'Play');
  const speedSel = el('select', { id: 'speed', 'aria-label': 'speed' },
    ...SPEEDS.map((s) => el('option', { value: s, selected: s === 1 }, `${s}×`)));
  const canvas = el('canvas', { class: 'timeline', id: 'timeline', 'aria-label': 'timeline' });
  const selText = el('span', { class: 'sel', id: 'selection' }, 'no selection');
  const levelSel = el('select', { id: 'relabel-level', 'aria-label': 'relabel level' },
    ...steer.levels.map(({ key, index }) => el('option', { value: key, selected: index === 0 }, `${key} rad/s`)));
  const undoBtn = el('button', { id: 'undo', title: 'Ctrl+Z' }, 'Undo');
  const redoBtn = el('button', { id: 'redo', title: 'Ctrl+Shift+Z' }, 'Redo');
  const editList = el('ul', { class: 'edits', id: 'edit-list' });
  const shiftIn = el('input', { type: 'number', id: 'shift-ms', min: 0, max: 2000, step: 10, value: 0, style: 'width:6rem' });
  const shiftOut = el('div', { id: 'shift-result' });
  const exportOut = el('span', { id: 'export-result', class: 'muted' });

  let frame = 0;
  let sel = null;
  let playing = false;
  let raf = 0;
  const timeline = createTimeline(canvas, data, {
    levels: steer.levels.map((lv) => lv.angular),
    onSeek: (i) => show(i),
    onSelect: (a, b) => setSel(a, b),
  });

  const loadColor = frameLoader(colorImg, (i) => `${base}/frames/${i}/color.jpg`, (i) => colorImg.setAttribute('data-frame', i));
  const loadDepth = frameLoader(depthImg, (i) => `${base}/frames/${i}/depth.jpg`, (i) => depthImg.setAttribute('data-frame', i));

  function show(i) {
    frame = Math.max(0, Math.min(data.n - 1, i));
    page.setAttribute('data-frame', frame);
    const kept = !!data.keep[frame];
    colorFig.classList.toggle('removed', !kept);
    depthFig.classList.toggle('removed', !kept);
    pos.textContent = `frame ${frame} / ${data.n - 1} · seq ${data.seq[frame]} · ${data.t_s[frame].toFixed(2)} s`
      + ` · applied ${data.applied[frame].toFixed(1)} · label ${data.label[frame].toFixed(1)}${kept ? '' : ' · removed'}`;
    timeline.setFrame(frame);
    loadColor(frame);
    loadDepth(frame);
  }

  function setSel(a, b) {
    sel = a === null ? null : [Math.min(a, b), Math.max(a, b)];
    timeline.setSelection(sel ? sel[0] : null, sel ? sel[1] : null);
    selText.textContent = sel ? `frames ${sel[0]}–${sel[1]} (${sel[1] - sel[0] + 1})` : 'no selection';
  }

  function renderEdits() {
    const eff = data;
    summary.textContent = `${eff.recorded} recorded · ${eff.effective} effective · ${eff.removed} removed · ${eff.relabeled} relabeled`;
    undoBtn.disabled = !eff.can_undo;
    redoBtn.disabled = !eff.can_redo;
    editList.replaceChildren(...eff.edits.map((e) => {
      const range = `[${e.start}, ${e.end})`;
      const what = e.kind === 'relabel'
        ? `relabel ${range} → ${Number(e.angular).toFixed(1)} rad/s: changes ${e.changes} of ${e.frames} frames`
        : `${e.kind} ${e.kind === 'trim' ? `keeps ${range}` : range}: removes ${e.removes} frames`;
      return el('li', { class: `${e.kind}${e.superseded ? ' superseded' : ''}`, 'data-edit': e.id },
        `#${e.id} ${what}${e.superseded ? ' (replaced by a later trim)' : ''}`);
    }));
    if (!eff.edits.length) editList.append(el('li', { class: 'muted' }, 'No edits: the session is as recorded.'));
  }

  async function refresh() {
    data = await getJSON(`${base}/timeline`);
    timeline.setData(data);
    renderEdits();
    show(frame);
  }

  async function act(fn) {
    error.textContent = '';
    try {
      await fn();
      await refresh();
    } catch (e) {
      error.textContent = e.message;
    }
  }

  const addEdit = (kind) => act(async () => {
    if (!sel) throw new Error('Select a range first: shift-drag on the timeline, or use In / Out.');
    const body = { kind, start: sel[0], end: sel[1] + 1 };
    if (kind === 'relabel') body.angular = Number(levelSel.value);
    await postJSON(`${base}/edits`, body);
  });
  const undo = () => act(() => postJSON(`${base}/edits/undo`));
  const redo = () => act(() => postJSON(`${base}/edits/redo`));

  function tick(t0, f0) {
    const speed = Number(speedSel.value);
    const start = data.t_s[f0];
    const loop = (now) => {
      if (!playing) return;
      const target = start + ((now - t0) / 1000) * speed;
      let i = frame;
      while (i < data.n - 1 && data.t_s[i + 1] <= target) i += 1;
      if (i !== frame) show(i);
      if (i >= data.n - 1) { setPlaying(false); return; }
      raf = requestAnimationFrame(loop);
    };
    raf = requestAnimationFrame(loop);
  }
  function setPlaying(on) {
    playing = on;
    playBtn.textContent = on ? 'Pause' : 'Play';
    page.setAttribute('data-playing', on ? '1' : '0');
    cancelAnimationFrame(raf);
    if (on) {
      if (frame >= data.n - 1) show(0);
      tick(performance.now(), frame);
    }
  }
  playBtn.addEventListener('click', () => setPlaying(!playing));
  speedSel.addEventListener('change', () => { if (playing) setPlaying(true); });

  async function showShift() {
    shiftOut.replaceChildren();
    try {
      const r = await getJSON(`${base}/labels?shift_ms=${Number(shiftIn.value) || 0}`);
      shiftOut.append(
        labelBars(steer.levels.map((lv) => lv.key), r.before, { after: r.after, width: 280, height: 60, labels: true, title: 'labels before and after the shift' }),
        el('p', { class: 'muted', id: 'shift-text' },
          `blue: as applied at capture · green: ${r.shift_ms} ms later — ${r.changed} of ${r.frames_before} labels change,`
          + ` ${r.dropped} frames at the end have no later command`),
      );
    } catch (e) {
      shiftOut.append(el('p', { class: 'error' }, e.message));
    }
  }

  function onKey(ev) {
    if (ev.target && ['INPUT', 'SELECT', 'TEXTAREA'].includes(ev.target.tagName)) return;
    if (ev.key === ' ') { ev.preventDefault(); setPlaying(!playing); }
    else if (ev.key === 'ArrowRight') { ev.preventDefault(); show(frame + (ev.shiftKey ? 10 : 1)); }
    else if (ev.key === 'ArrowLeft') { ev.preventDefault(); show(frame - (ev.shiftKey ? 10 : 1)); }
    else if (ev.key === 'Home') { ev.preventDefault(); show(0); }
    else if (ev.key === 'End') { ev.preventDefault(); show(data.n - 1); }
    else if (ev.key === 'i') setSel(frame, sel ? Math.max(sel[1], frame) : frame);
    else if (ev.key === 'o') setSel(sel ? Math.min(sel[0], frame) : frame, frame);
    else if ((ev.ctrlKey || ev.metaKey) && ev.key.toLowerCase() === 'z') { ev.preventDefault(); (ev.shiftKey ? redo : undo)(); }
    else if ((ev.ctrlKey || ev.metaKey) && ev.key.toLowerCase() === 'y') { ev.preventDefault(); redo(); }
  }
  document.addEventListener('keydown', onKey);

  const started = info.started_at ? new Date(info.started_at).toLocaleString() : '';
  page.append(
    el('div', { class: 'cur-toolbar' },
      el('h1', { style: 'margin:0' }, info.id),
      el('span', { class: 'muted' }, `${info.robot_id} · ${info.world || 'world ?'} · ${started} · ${bytes(info.bytes)}`),
      info.recovered ? el('span', { class: 'flag', title: 'recovered after a crash' }, 'recovered') : null,
      data.truncated ? el('span', { class: 'flag bad' }, 'file not finished') : null,
      el('span', { class: 'spacer' }),
      el('a', { href: '#/sessions' }, '← all sessions')),
    el('div', { class: 'viewer' }, colorFig, depthFig),
    el('div', { class: 'transport' },
      el('button', { id: 'prev', onclick: () => show(frame - 1), title: '←' }, '◀'),
      playBtn,
      el('button', { id: 'next', onclick: () => show(frame + 1), title: '→' }, '▶'),
      speedSel, pos),
    canvas,
    el('div', { class: 'legend' },
      el('span', {}, el('i', { style: 'background:#8b97a5' }), 'applied (recorded)'),
      el('span', {}, el('i', { style: 'background:#4aa3ff' }), 'label (after edits)'),
      el('span', {}, el('i', { style: 'background:#f0b429' }), 'sent'),
      el('span', {}, el('i', { style: 'background:rgba(255,90,95,0.5)' }), 'removed'),
      el('span', {}, el('i', { style: 'background:#ff5a5f' }), '▼ collision'),
      el('span', {}, el('i', { style: 'background:#ff9f1a' }), '▼ watchdog stop'),
      el('span', {}, el('i', { style: 'background:#b58cff' }), '▼ frames lost')),
    el('div', { class: 'editbar' },
      el('button', { id: 'mark-in', onclick: () => setSel(frame, sel ? Math.max(sel[1], frame) : frame), title: 'i' }, 'In'),
      el('button', { id: 'mark-out', onclick: () => setSel(sel ? Math.min(sel[0], frame) : frame, frame), title: 'o' }, 'Out'),
      selText,
      el('button', { id: 'do-trim', onclick: () => addEdit('trim') }, 'Trim to selection'),
      el('button', { id: 'do-exclude', onclick: () => addEdit('exclude') }, 'Exclude selection'),
      el('button', { id: 'do-relabel', onclick: () => addEdit('relabel') }, 'Relabel to'), levelSel,
      el('span', { class: 'spacer' }), undoBtn, redoBtn),
    error,
    el('div', { class: 'cur-grid' },
      el('div', { class: 'cur-panel' }, el('h2', {}, 'Edits '), summary, editList),
      el('div', { class: 'cur-panel' },
        el('h2', {}, 'Label latency shift'),
        el('label', {}, 'use the command ', shiftIn, ' ms after capture ', el('button', { id: 'shift-show', onclick: showShift }, 'Show')),
        shiftOut)),
    el('div', { class: 'cur-toolbar', style: 'margin-top:0.75rem' },
      el('button', { id: 'export', onclick: (ev) => {
        // Writing the edited copy reads the whole recording: say so until it is done.
        const button = ev.currentTarget;
        button.disabled = true;
        exportOut.textContent = `exporting ${info.id} with its edits…`;
        act(async () => {
          const r = await postJSON(`${base}/export`);
          button.disabled = false; // with the result, in the same step: the link and the button come back together
          exportOut.replaceChildren(el('a', { href: r.url, download: '' }, `${r.frames} frames, ${bytes(r.bytes)}`), ` → ${r.path}`);
        }).finally(() => {
          button.disabled = false;
          if (exportOut.textContent.startsWith('exporting')) exportOut.textContent = '';
        });
      } }, 'Export edited MCAP'),
      exportOut,
      el('span', { class: 'spacer' }),
      el('button', { id: 'delete', onclick: () => act(async () => {
        if (!window.confirm(`Move ${info.id} to the trash? It can be restored.`)) return;
        await deleteJSON(base);
        ctx.navigate('sessions');
      }) }, 'Move to trash')),
  );
  root.append(page);
  undoBtn.addEventListener('click', undo);
  redoBtn.addEventListener('click', redo);
  renderEdits();
  show(0);
  showShift();
  return () => {
    playing = false;
    cancelAnimationFrame(raf);
    timeline.destroy();
    document.removeEventListener('keydown', onKey);
  };
}
