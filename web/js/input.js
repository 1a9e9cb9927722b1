// Operator input: keyboard (arrows and WASD step the steering, go and stop; space stops),
// and the Gamepad API (left stick quantized to the 7 levels; A = go, B = stop).

const KEYMAP = {
  ArrowLeft: 'left', KeyA: 'left',
  ArrowRight: 'right', KeyD: 'right',
  ArrowUp: 'go', KeyW: 'go',
  ArrowDown: 'stop', KeyS: 'stop',
  Space: 'estop',
  KeyX: 'straight',
};

/** Call onIntent(intent, t0) for key presses; returns a function that unbinds. */
export function bindKeyboard(onIntent) {
  const handler = (ev) => {
    if (ev.target && /^(INPUT|TEXTAREA|SELECT)$/.test(ev.target.tagName)) return;
    const intent = KEYMAP[ev.code];
    if (!intent || ev.repeat && intent !== 'left' && intent !== 'right') return;
    ev.preventDefault();
    onIntent(intent, performance.timeOrigin + ev.timeStamp);
  };
  window.addEventListener('keydown', handler);
  return () => window.removeEventListener('keydown', handler);
}

/** Stick x in -1..1 to a steering level (stick left turns left: positive level). */
export function stickToLevel(x, deadzone = 0.15) {
  if (Math.abs(x) < deadzone) return 0;
  const scaled = (Math.abs(x) - deadzone) / (1 - deadzone);
  return -Math.sign(x) * Math.min(3, Math.max(1, Math.round(scaled * 3)));
}

/** Poll gamepads each animation frame; calls onLevel(level) on change, onButton('go'|'stop'). */
export function bindGamepad(onLevel, onButton, onConnected) {
  let level = null;
  const pressed = {};
  let raf = 0;
  const tick = () => {
    const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter(Boolean) : [];
    onConnected?.(pads.length > 0 ? pads[0].id : null);
    if (pads.length) {
      const p = pads[0];
      const l = stickToLevel(p.axes[0] || 0);
      if (l !== level) { if (level !== null) onLevel(l); level = l; }
      for (const [i, name] of [[0, 'go'], [1, 'stop']]) {
        const down = !!(p.buttons[i] && p.buttons[i].pressed);
        if (down && !pressed[i]) onButton(name);
        pressed[i] = down;
      }
    }
    raf = requestAnimationFrame(tick);
  };
  raf = requestAnimationFrame(tick);
  return () => cancelAnimationFrame(raf);
}
