// The autopilot widget for the Drive page: which model is driving (name, run, sha256, rate,
// inference time, raw output, gates) and the Autopilot / Teleop switch.
//
// Mount: const ap = mountAutopilot(container, { robotId, sendIntent: (i) => act(i) });
// then call ap.update(state) from the control socket's onState, and ap.close() on cleanup.
// Key: P toggles autopilot (press any steering key, Go or Stop to take over).
import { el, ms } from './format.js';

const short = (sha) => (sha ? `${sha.slice(0, 12)}…` : '–');

export function mountAutopilot(root, { robotId, sendIntent }) {
  const field = (id, label) => el('div', { class: 'stat' }, el('span', { class: 'k' }, label), el('span', { class: 'v', 'data-ap': id }, '–'));
  const btn = el('button', { id: 'btn-autopilot', class: 'secondary', title: 'P: autopilot on/off; any steering key takes over',
    onclick: () => toggle() }, 'Autopilot');
  const box = el('div', { class: 'autopilot stats', id: 'autopilot', 'data-robot': robotId },
    el('div', { class: 'stat' }, el('span', { class: 'k' }, 'autopilot'), btn),
    field('model', 'driving model'), field('sha', 'sha256'), field('hz', 'autopilot rate'),
    field('inf', 'inference'), field('lat', 'capture → applied'), field('raw', 'raw output'), field('gates', 'gates rgb / depth'));
  root.append(box);
  let mode = null;
  const set = (id, text, cls) => { const e = box.querySelector(`[data-ap="${id}"]`); e.textContent = text; if (cls !== undefined) e.dataset.state = cls; };

  function toggle() { sendIntent(mode === 'autopilot' ? 'teleop' : 'autopilot'); }

  function update(st) {
    if (!st) return;
    mode = st.mode;
    const ap = (st.extra || {}).autopilot;
    btn.classList.toggle('active', mode === 'autopilot');
    btn.textContent = mode === 'autopilot' ? 'Autopilot ON (take over)' : 'Autopilot';
    box.dataset.mode = mode;
    if (!ap) {
      set('model', st.stop_reason === 'no_model' ? 'no model loaded' : 'none', st.stop_reason === 'no_model' ? 'bad' : undefined);
      for (const k of ['sha', 'hz', 'inf', 'lat', 'raw', 'gates']) set(k, '–');
      return;
    }
    set('model', `${ap.model || ap.name}${ap.backend ? ` (${ap.backend})` : ''}`, mode === 'autopilot' ? 'ok' : undefined);
    set('sha', short(ap.sha256));
    set('hz', ap.hz !== undefined ? `${ap.hz.toFixed(1)} Hz` : '–', ap.hz !== undefined && ap.hz < 10 ? 'warn' : undefined);
    set('inf', ms(ap.inference_ms));
    set('lat', ms(ap.latency_ms));
    set('raw', ap.raw === null || ap.raw === undefined ? '–' : `${ap.raw.toFixed(3)} rad/s`);
    set('gates', ap.gates ? ap.gates.map((g) => g.toFixed(2)).join(' / ') : '–');
  }

  const onKey = (ev) => {
    if (ev.target && ['INPUT', 'TEXTAREA', 'SELECT'].includes(ev.target.tagName)) return;
    if (ev.key === 'p' || ev.key === 'P') { ev.preventDefault(); toggle(); }
  };
  window.addEventListener('keydown', onKey);
  return { update, close: () => { window.removeEventListener('keydown', onKey); box.remove(); } };
}
