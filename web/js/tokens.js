// Access tokens, for operators (the System page shows this panel): the list (name, id, role,
// created, expiry, last use), a form that makes one and shows its secret once with a Copy
// button, and Revoke with a confirmation. Data: GET/POST /api/auth/tokens,
// DELETE /api/auth/tokens/{kid}; the server keeps only a digest of each secret, so a secret
// lost after this panel is closed cannot be shown again: make a new token instead.
import { getJSON, postJSON, deleteJSON } from './api.js';
import { el } from './format.js';

const EXPIRY_DAYS = [['', 'never (until revoked)'], ['1', 'in 1 day'], ['7', 'in 7 days'], ['30', 'in 30 days'],
  ['90', 'in 90 days'], ['365', 'in a year']];

function when(iso) {
  if (!iso) return null;
  return el('time', { datetime: iso }, new Date(iso).toLocaleString());
}

async function copy(input, status) {
  try {
    await navigator.clipboard.writeText(input.value);
  } catch (e) {
    // No clipboard API (plain http from another machine): select it for Ctrl-C.
    input.select();
    if (!document.execCommand('copy')) {
      status.textContent = 'Selected: press Ctrl-C (or ⌘-C) to copy.';
      return;
    }
  }
  status.textContent = 'Copied.';
}

function secretField(label, value, id) {
  const input = el('input', { id, type: 'text', readonly: true, value, spellcheck: 'false', autocomplete: 'off',
    class: 'secret', onfocus: (e) => e.target.select() });
  const status = el('span', { class: 'muted', role: 'status' });
  return el('div', { class: 'secret-row' }, el('label', { for: id }, label), input,
    el('button', { type: 'button', onclick: () => copy(input, status) }, `Copy ${label.toLowerCase()}`), status);
}

function row(t, onRevoke) {
  const expires = t.expires_at ? [when(t.expires_at), t.expired ? el('span', { class: 'bad' }, ' (expired)') : null]
    : el('span', { class: 'muted' }, 'never');
  const used = t.last_used_at ? when(t.last_used_at) : el('span', { class: 'muted' }, 'not since the server started');
  const name = [t.name, t.yours ? el('span', { class: 'badge' }, 'you') : null];
  return el('tr', { 'data-kid': t.kid },
    el('td', {}, name), el('td', {}, el('code', {}, t.kid)),
    el('td', {}, el('span', { class: 'badge', 'data-state': t.role }, t.role)),
    el('td', {}, when(t.created_at)), el('td', {}, expires), el('td', {}, used),
    el('td', {}, el('button', { type: 'button', class: 'danger', 'aria-label': `Revoke ${t.name} (${t.kid})`,
      onclick: () => onRevoke(t) }, 'Revoke')));
}

/** The panel; a note when login is off; null when this user may not manage tokens (a viewer). */
export async function tokenPanel() {
  const me = await getJSON('/api/auth/me').catch(() => null);
  if (me && !me.auth) {
    return el('section', { class: 'tokens', 'aria-labelledby': 'tokens-title' },
      el('h2', { id: 'tokens-title' }, 'Access tokens'),
      el('p', { class: 'muted' }, 'Login is off on this server (--no-auth): anyone who reaches it may drive, ',
        'and there are no tokens. Restart it without --no-auth to require sign-in.'));
  }
  if (!me || me.role !== 'operator') return null;

  const list = el('tbody');
  const error = el('p', { class: 'error', role: 'alert' });
  const made = el('div', { id: 'new-token-secret' });
  const name = el('input', { id: 'token-name', name: 'name', required: true, maxlength: '64', pattern: '[\\w .@\\-]+',
    placeholder: 'e.g. guest, foxglove, lab-laptop', autocomplete: 'off' });
  const role = el('select', { id: 'token-role', name: 'role' },
    el('option', { value: 'viewer' }, 'viewer: watch, e-stop'), el('option', { value: 'operator' }, 'operator: drive, record, manage'));
  const expiry = el('select', { id: 'token-expiry', name: 'expires' },
    ...EXPIRY_DAYS.map(([v, label]) => el('option', { value: v, selected: v === '30' }, label)));
  const form = el('form', { id: 'new-token', class: 'token-form' },
    el('label', { for: 'token-name' }, 'Name'), name, el('label', { for: 'token-role' }, 'Role'), role,
    el('label', { for: 'token-expiry' }, 'Expires'), expiry, el('button', { type: 'submit' }, 'Create token'));

  async function load() {
    try {
      const tokens = await getJSON('/api/auth/tokens');
      tokens.sort((a, b) => (a.created_at < b.created_at ? 1 : -1));
      list.replaceChildren(...tokens.map((t) => row(t, revoke)));
      error.textContent = '';
    } catch (e) {
      error.textContent = `cannot list the tokens: ${e.message}`;
    }
  }

  async function revoke(t) {
    const self = t.yours ? ' This is the token you are signed in with: you will be signed out.' : '';
    if (!window.confirm(`Revoke “${t.name}” (${t.kid})? Its sessions end and its open connections close at once.${self}`)) return;
    try {
      await deleteJSON(`/api/auth/tokens/${encodeURIComponent(t.kid)}`);
    } catch (e) {
      error.textContent = `cannot revoke ${t.kid}: ${e.message}`;
    }
    await load();
  }

  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    const body = { name: name.value.trim(), role: role.value };
    if (expiry.value) body.expires_in_days = Number(expiry.value);
    try {
      const t = await postJSON('/api/auth/tokens', body);
      const until = t.expires_at ? `valid until ${new Date(t.expires_at).toLocaleString()}` : 'valid until revoked';
      made.replaceChildren(el('div', { class: 'token-made', role: 'status' },
        el('p', {}, el('strong', {}, `Token “${body.name}” made (${t.role}, ${until}). `),
          'Copy it now: it is shown only this once, and only its digest is kept.'),
        secretField('Token', t.token, 'new-token-value'),
        secretField('Sign-in link', t.link, 'new-token-link'),
        el('p', { class: 'muted' }, 'The link signs in one browser once, within an hour; the token works for scripts ',
          '(Authorization: Bearer …) and on the login page.'),
        el('button', { type: 'button', onclick: () => made.replaceChildren() }, 'Done: hide it')));
      form.reset();
      expiry.value = '30';
      error.textContent = '';
      await load();
    } catch (e) {
      error.textContent = `cannot make the token: ${e.message}`;
    }
  });

  await load();
  return el('section', { class: 'tokens', 'aria-labelledby': 'tokens-title' },
    el('h2', { id: 'tokens-title' }, 'Access tokens'),
    el('p', { class: 'muted' }, 'Who may sign in to this server. Viewers watch and may press the emergency stop; ',
      'operators also drive, record, train, deploy and manage tokens. Revoking ends a token’s sessions and closes its sockets.'),
    form, made, error,
    el('table', { class: 'keys', id: 'token-list' },
      el('thead', {}, el('tr', {}, ...['name', 'id', 'role', 'created', 'expires', 'last used', ''].map(
        (h) => el('th', { scope: 'col' }, h || el('span', { class: 'visually-hidden' }, 'actions'))))),
      list));
}
