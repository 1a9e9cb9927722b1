// The Drive page: live color + depth, the steering scale (levels from the server), robot and watchdog state,
// latency figures, recording, and every way to drive (keyboard, gamepad, touch buttons).
// Steering changes show at once (optimistic); the server's `control` messages confirm them.
import { getJSON, postJSON } from '../api.js';
import { ControlSocket } from '../control.js';
import { LiveView } from '../live.js';
import { bindKeyboard, bindGamepad, keyboardHelp } from '../input.js';
import { steering } from '../steering.js';
import { el, bytes, duration, ms } from '../format.js';
import { mountAutopilot } from '../autopilot_widget.js';

const OPERATOR_KEY = 'steerlab.operator';

function operatorName() {
  let n = localStorage.getItem(OPERATOR_KEY);
  if (!n) { n = `op-${Math.random().toString(36).slice(2, 6)}`; localStorage.setItem(OPERATOR_KEY, n); }
  return n;
}

export async function mount(root, ctx) {
  const [robots, steer] = await Promise.all([getJSON('/api/robots').catch(() => []), steering()]);
  // Left to right on screen: the hardest left turn (the highest index) first.
  const levels = [...steer.levels].sort((a, b) => b.index - a.index);
  const maxLevel = Math.max(...levels.map((lv) => lv.index));
  const minLevel = Math.min(...levels.map((lv) => lv.index));
  const alive = robots.filter((r) => r.alive);
  const wanted = ctx.params.get('robot');
  const robotId = wanted || (alive[0] || robots[0] || {}).robot_id;

  const picker = el('select', { id: 'robot-picker', 'aria-label': 'Robot' });
  const fillPicker = (list) => {
    const ids = new Set(list.map((r) => r.robot_id));
    if (robotId) ids.add(robotId);
    picker.replaceChildren(...[...ids].sort().map((id) => {
      const r = list.find((x) => x.robot_id === id);
      return el('option', { value: id, selected: id === robotId }, `${id}${r && !r.alive ? ' (offline)' : ''}`);
    }));
  };
  fillPicker(robots);
  picker.addEventListener('change', () => ctx.navigate('drive', { robot: picker.value }));

  if (!robotId) {
    root.append(el('section', { class: 'page drive empty' },
      el('h1', {}, 'Drive'),
      el('p', {}, 'No robot has connected yet. Start one with ', el('code', {}, 'steerlab demo'),
        ' or ', el('code', {}, 'steerlab agent --connect tcp/<server>:7447'), '.')));
    const t = setInterval(async () => {
      const list = await getJSON('/api/robots').catch(() => []);
      if (list.length) ctx.navigate('drive', { robot: list[0].robot_id });
    }, 1000);
    return () => clearInterval(t);
  }

  // ---- layout ---------------------------------------------------------------------------
  const colorCv = el('canvas', { id: 'live-color', width: 240, height: 240, 'aria-label': 'color camera' });
  const depthCv = el('canvas', { id: 'live-depth', width: 240, height: 240, 'aria-label': 'depth camera' });
  const scale = el('div', { class: 'scale', id: 'steering-scale', role: 'group', 'aria-label': 'steering level' },
    levels.map(({ index: lv, key }) => el('button', { class: 'lvl', 'data-level': lv, title: `${key} rad/s`,
      onclick: () => act('level', { level: lv }) },
    el('span', { class: 'lvl-arrow' }, lv > 0 ? '◀'.repeat(lv) : lv < 0 ? '▶'.repeat(-lv) : '▲'),
    el('span', { class: 'lvl-val' }, key))));
  const field = (id, label) => el('div', { class: 'stat' }, el('span', { class: 'k' }, label), el('span', { class: 'v', id }, '–'));
  const roleBadge = el('span', { class: 'badge', id: 'role' }, 'connecting');
  const takeoverBtn = el('button', { id: 'takeover', class: 'secondary', onclick: () => control.takeover() }, 'Take over');
  const goBtn = el('button', { id: 'btn-go', class: 'go', onclick: () => act('go') }, 'Go');
  const stopBtn = el('button', { id: 'btn-stop', class: 'stop', onclick: () => act('stop') }, 'Stop');
  const estopBtn = el('button', { id: 'estop', class: 'estop', onclick: () => act('estop') }, 'EMERGENCY STOP');
  const recBtn = el('button', { id: 'record', class: 'record', onclick: () => toggleRecord() }, '● Record');
  const sessionsList = el('ul', { id: 'sessions', class: 'sessions' });

  const page = el('section', { class: 'page drive' },
    el('div', { class: 'toolbar' },
      el('label', {}, 'Robot ', picker), roleBadge, el('span', { id: 'operator', class: 'muted' }), takeoverBtn,
      el('span', { class: 'spacer' }), estopBtn),
    el('div', { class: 'live' },
      el('figure', {}, colorCv, el('figcaption', {}, 'color')),
      el('figure', {}, depthCv, el('figcaption', {}, 'depth'))),
    el('div', { class: 'drivebar' },
      el('button', { class: 'dir', id: 'btn-left', onclick: () => act('left'), 'aria-label': 'steer left' }, '◀'),
      scale,
      el('button', { class: 'dir', id: 'btn-right', onclick: () => act('right'), 'aria-label': 'steer right' }, '▶'),
      goBtn, stopBtn),
    el('div', { class: 'stats' },
      field('st-conn', 'robot'), field('st-motion', 'motion'), field('st-watchdog', 'watchdog'),
      field('st-fps', 'fps'), field('st-age', 'frame age'), field('st-rtt', 'command RTT'),
      field('st-applied', 'applied'), field('st-pose', 'pose'), field('st-collisions', 'collisions')),
    el('div', { id: 'autopilot-slot' }),
    el('div', { class: 'recbar' }, recBtn,
      field('rec-elapsed', 'elapsed'), field('rec-frames', 'frames'), field('rec-size', 'size'), field('rec-lost', 'dropped')),
    sessionsList,
    el('p', { class: 'help muted' },
      `${keyboardHelp(steer.keyboard)} · gamepad: stick steers, A go, B stop`,
      el('span', { id: 'gamepad' })));
  root.append(page);

  // Look elements up in this page's own section: after leaving the page (or re-mounting it),
  // late socket callbacks find nothing and do nothing, instead of writing into another page.
  const $ = (id) => page.querySelector(`#${id}`);
  const set = (id, text, cls = '') => {
    const e = $(id);
    if (!e) return;
    e.textContent = text;
    e.dataset.state = cls;
  };

  // ---- state ----------------------------------------------------------------------------
  const ui = { level: 0, going: false, unconfirmed: 0, role: null, lastState: null, stateAt: 0, rtt: null, recording: null };

  function renderControl() {
    for (const b of scale.querySelectorAll('.lvl')) b.classList.toggle('active', Number(b.dataset.level) === ui.level);
    scale.dataset.going = ui.going ? '1' : '0';
    goBtn.classList.toggle('active', ui.going);
    stopBtn.classList.toggle('active', !ui.going);
    const operator = ui.role === 'operator';
    page.dataset.role = ui.role || 'none';
    for (const b of page.querySelectorAll('.drivebar button')) b.disabled = !operator;
    takeoverBtn.hidden = operator;
  }

  function act(intent, extra = {}, t0) {
    if (intent === 'estop') {
      ui.going = false;
      renderControl();
      control.estop();
      return;
    }
    if (ui.role !== 'operator') { flash('You are viewing: take over to drive.'); return; }
    // Optimistic: show the new level / motion at once, before the server confirms.
    if (intent === 'left') ui.level = Math.min(maxLevel, ui.level + 1);
    else if (intent === 'right') ui.level = Math.max(minLevel, ui.level - 1);
    else if (intent === 'straight') ui.level = 0;
    else if (intent === 'level') ui.level = extra.level;
    else if (intent === 'go' || intent === 'autopilot') ui.going = true;
    else if (intent === 'stop') ui.going = false;
    renderControl();
    ui.unconfirmed = control.intent(intent, extra, t0);
  }

  let flashTimer = 0;
  function flash(text) {
    let f = page.querySelector('.flash');
    if (!f) { f = el('div', { class: 'flash', role: 'status' }); page.append(f); }
    f.textContent = text;
    clearTimeout(flashTimer);
    flashTimer = setTimeout(() => f.remove(), 2500);
  }

  function renderState() {
    const st = ui.lastState;
    const fresh = st && performance.now() - ui.stateAt < 1000;
    set('st-conn', !control.open ? 'server lost' : fresh ? 'connected' : 'no data', !control.open || !fresh ? 'bad' : 'ok');
    if (!st) return;
    set('st-watchdog', st.stop_reason ? `stopped: ${st.stop_reason}` : 'ok', st.stop_reason ? 'warn' : 'ok');
    set('st-motion', st.mode, st.mode === 'stop' ? 'warn' : 'ok');
    set('st-applied', `${st.applied.linear.toFixed(2)} m/s, ${st.applied.angular.toFixed(1)} rad/s`);
    set('st-pose', st.pose ? `x ${st.pose[0].toFixed(2)} y ${st.pose[1].toFixed(2)} θ ${(st.pose[2] * 180 / Math.PI).toFixed(0)}°` : '–');
    set('st-collisions', `${st.collisions}${st.in_collision ? ' (touching)' : ''}`, st.in_collision ? 'bad' : undefined);
  }

  // ---- sockets --------------------------------------------------------------------------
  const autopilot = mountAutopilot($('autopilot-slot'), { robotId, sendIntent: (i) => act(i) });
  const control = new ControlSocket(robotId, operatorName(), {
    onRole: (m) => {
      if (m.role === 'operator' && ui.role !== 'operator') ui.unconfirmed = 0;
      ui.role = m.role;
      set('role', m.role, m.role);
      set('operator', m.role === 'viewer' && m.operator ? `driven by ${m.operator}` : '');
      renderControl();
    },
    onControl: (m) => {
      // While our own intents are still on their way, this echo is older than what we show.
      const stale = ui.role === 'operator' && m.operator_cid < ui.unconfirmed;
      if (!stale) { ui.level = m.level; ui.going = m.going; }
      if (m.stop_reason && m.stop_reason !== 'operator' && m.stop_reason !== 'idle') flash(`stopped: ${m.stop_reason}`);
      renderControl();
    },
    onState: (st) => { ui.lastState = st; ui.stateAt = performance.now(); renderState(); autopilot.update(st); },
    onAck: (rtt) => { ui.rtt = rtt; set('st-rtt', ms(rtt)); },
    onError: (msg) => flash(msg),
    onStatus: (open) => {
      if (!open) { ui.role = null; set('role', 'disconnected', 'bad'); renderControl(); }
      renderState();
    },
  });
  const live = new LiveView(robotId, colorCv, depthCv, (_h, s) => {
    set('st-fps', s.fps.toFixed(1));
    set('st-age', ms(s.ageMs), s.ageMs > 200 ? 'warn' : 'ok');
  });

  // ---- recording ------------------------------------------------------------------------
  async function toggleRecord() {
    recBtn.disabled = true;
    try {
      if (ui.recording) {
        await postJSON(`/api/recording/${encodeURIComponent(robotId)}/stop`);
        ui.recording = null;
        refreshSessions();
      } else {
        const r = await postJSON(`/api/recording/${encodeURIComponent(robotId)}/start`, { operator: operatorName() });
        ui.recording = r.status || { session_id: r.session_id };
      }
    } catch (e) {
      flash(`recording: ${e.message}`);
    }
    recBtn.disabled = false;
    renderRecording();
  }

  async function refreshSessions() {
    const list = await getJSON(`/api/recording/${encodeURIComponent(robotId)}/sessions?limit=5`).catch(() => []);
    sessionsList.replaceChildren(...list.map((s) => el('li', { 'data-session': s.id },
      el('code', {}, s.id), ` · ${s.status} · ${s.frames} frames · ${bytes(s.bytes)} · ${duration(s.duration_s)}`,
      s.lost ? ` · ${s.lost} dropped` : '')));
  }

  function renderRecording() {
    const r = ui.recording;
    recBtn.classList.toggle('on', !!r);
    recBtn.textContent = r ? '■ Stop recording' : '● Record';
    set('rec-elapsed', r ? duration(r.elapsed_s) : '–');
    set('rec-frames', r ? String(r.frames ?? 0) : '–');
    set('rec-size', r ? bytes(r.bytes) : '–');
    const lost = r ? (r.lost_gap || 0) + (r.lost_overflow || 0) + (r.lost_bad || 0) : null;
    set('rec-lost', r ? String(lost) : '–', lost ? 'warn' : undefined);
  }

  async function pollSlow() {
    const list = await getJSON('/api/robots').catch(() => null);
    if (list) {
      fillPicker(list);
      const me = list.find((r) => r.robot_id === robotId);
      if (me && me.recording !== undefined) ui.recording = me.recording;
      renderRecording();
    }
    renderState();
  }

  const unbindKeys = bindKeyboard(steer.keyboard, (intent, t0) => act(intent, {}, t0));
  const unbindPad = bindGamepad(maxLevel,
    (level) => act('level', { level }),
    (b) => act(b),
    (id) => set('gamepad', id ? ` · gamepad: ${id}` : ''));
  const slow = setInterval(pollSlow, 500);
  renderControl();
  renderRecording();
  pollSlow();
  refreshSessions();

  return () => {
    clearInterval(slow);
    clearTimeout(flashTimer);
    unbindKeys();
    unbindPad();
    live.close();
    control.close();
    autopilot.close();
  };
}
