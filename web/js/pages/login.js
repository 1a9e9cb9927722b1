// The login page (#/login): paste a token (the operator token printed at first start, or one
// an operator made for you) to get a session cookie. One-time links (/login?token=...) sign in
// without this page; a used or expired link lands here with ?error=link.
import { postJSON, getJSON } from '../api.js';
import { el } from '../format.js';

export async function mount(root, ctx) {
  const me = await getJSON('/api/auth/me').catch(() => ({ auth: true, role: null }));
  const msg = el('p', { id: 'login-msg', role: 'status' });
  if (ctx.params.get('error') === 'link') {
    msg.textContent = 'That sign-in link was already used or has expired. Paste a token, or ask for a new link.';
    msg.className = 'error';
  }
  if (!me.auth || me.role) {
    msg.textContent = me.auth ? `Signed in as ${me.name} (${me.role}).` : 'This server does not require a login.';
    msg.className = '';
  }
  const input = el('input', { id: 'login-token', type: 'password', autocomplete: 'current-password',
    placeholder: 'stl_…', required: true, size: 48, 'aria-label': 'Token' });
  const form = el('form', { id: 'login-form', class: 'card' },
    el('h2', {}, 'Sign in to steerlab'),
    el('p', {}, 'This robot can be driven from here, so the server needs a token. ',
      'Use the operator token shown when the server first started, or the one-time link it printed.'),
    el('label', {}, 'Token ', input),
    el('button', { type: 'submit', id: 'login-submit' }, 'Sign in'),
    msg);
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    msg.className = '';
    msg.textContent = 'Signing in…';
    try {
      const who = await postJSON('/api/auth/login', { token: input.value.trim() });
      input.value = '';
      msg.textContent = `Signed in as ${who.name} (${who.role}).`;
      window.dispatchEvent(new CustomEvent('steerlab-auth'));
      ctx.navigate('drive');
    } catch (e) {
      msg.className = 'error';
      msg.textContent = e.status === 429 ? 'Too many attempts; wait a minute.' : 'Wrong token.';
    }
  });
  root.append(form);
  input.focus();
}
