// Operator input: the keyboard, with the bindings the server defines (GET /api/steering's
// `keyboard`), and the Gamepad API (left stick quantized to the steering levels; A = go, B = stop).

const KEY_NAMES = { ArrowLeft: '←', ArrowRight: '→', ArrowUp: '↑', ArrowDown: '↓' };

/** A key code as the help line shows it: "ArrowLeft" -> "←", "KeyA" -> "A". */
export function keyName(code) {
  return KEY_NAMES[code] || code.replace(/^Key/, '');
}

/** The help line for `keyboard` ([{intent, codes, help}]): "←/A step steering left · ...". */
export function keyboardHelp(keyboard) {
  return keyboard.map((b) => `${b.codes.map(keyName).join('/')} ${b.help}`).join(' · ');
}

/** Call onIntent(intent, t0) for presses of the keys in `keyboard`; returns a function that unbinds. */
export function bindKeyboard(keyboard, onIntent) {
  const keymap = Object.fromEntries(keyboard.flatMap((b) => b.codes.map((c) => [c, b.intent])));
  const handler = (ev) => {
    if (ev.target && /^(INPUT|TEXTAREA|SELECT)$/.test(ev.target.tagName)) return;
    const intent = keymap[ev.code];
    if (!intent || ev.repeat && intent !== 'left' && intent !== 'right') return;
    ev.preventDefault();
    onIntent(intent, performance.timeOrigin + ev.timeStamp);
  };
  window.addEventListener('keydown', handler);
  return () => window.removeEventListener('keydown', handler);
}

/** Stick x in -1..1 to a steering level -maxLevel..maxLevel (stick left turns left: positive level). */
export function stickToLevel(x, maxLevel, deadzone = 0.15) {
  if (Math.abs(x) < deadzone) return 0;
  const scaled = (Math.abs(x) - deadzone) / (1 - deadzone);
  return -Math.sign(x) * Math.min(maxLevel, Math.max(1, Math.round(scaled * maxLevel)));
}

/** Poll gamepads each animation frame; calls onLevel(level) on change (levels up to
 * ±maxLevel), onButton('go'|'stop'). */
export function bindGamepad(maxLevel, onLevel, onButton, onConnected) {
  let level = null;
  const pressed = {};
  let raf = 0;
  const tick = () => {
    const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter(Boolean) : [];
    onConnected?.(pads.length > 0 ? pads[0].id : null);
    if (pads.length) {
      const p = pads[0];
      const l = stickToLevel(p.axes[0] || 0, maxLevel);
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
