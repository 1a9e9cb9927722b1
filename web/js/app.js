// The hash router: #/<page>?<params>. Loads the page module, mounts it into <main>, and
// runs its cleanup before the next page mounts.
import { PAGES, DEFAULT_PAGE } from './pages.js';
import { getJSON, postJSON } from './api.js';

// The login page is not in the registry's nav: it is reached when the API says 401.
const LOGIN = { name: 'login', title: 'Sign in', nav: false, load: () => import('./pages/login.js') };

const root = document.getElementById('app');
const nav = document.getElementById('nav');
let cleanup = null;
let mountToken = 0;

function parseHash() {
  const raw = location.hash.replace(/^#\/?/, '');
  const [name, query = ''] = raw.split('?');
  return { name: name || DEFAULT_PAGE, params: new URLSearchParams(query) };
}

export function navigate(name, params = {}) {
  const q = new URLSearchParams(params).toString();
  location.hash = `#/${name}${q ? '?' + q : ''}`;
}

function renderNav(active) {
  nav.replaceChildren(...PAGES.filter((p) => p.nav !== false || p.name === active).map((p) => {
    const a = document.createElement('a');
    a.href = `#/${p.name}`;
    a.textContent = p.title;
    if (p.name === active) a.setAttribute('aria-current', 'page');
    return a;
  }));
}

async function route() {
  const { name, params } = parseHash();
  const page = name === 'login' ? LOGIN
    : PAGES.find((p) => p.name === name) || PAGES.find((p) => p.name === DEFAULT_PAGE);
  const token = ++mountToken;
  if (cleanup) { try { cleanup(); } catch (e) { console.error(e); } cleanup = null; }
  renderNav(page.name);
  document.title = `${page.title} · steerlab`;
  root.replaceChildren();
  try {
    const mod = await page.load();
    if (token !== mountToken) return;
    const c = await mod.mount(root, { params, navigate });
    if (token !== mountToken) { if (typeof c === 'function') c(); return; }
    cleanup = typeof c === 'function' ? c : null;
  } catch (e) {
    console.error(e);
    const p = document.createElement('p');
    p.className = 'error';
    p.textContent = `This page failed to load: ${e.message}`;
    root.replaceChildren(p);
  }
}

async function pollHealth() {
  const el = document.getElementById('health');
  try {
    const h = await getJSON('/api/health');
    el.textContent = `${h.robots} robot${h.robots === 1 ? '' : 's'} online`;
    el.className = 'health ok';
  } catch (e) {
    el.textContent = 'server unreachable';
    el.className = 'health bad';
  }
}

// Who is signed in: a badge with the role and a sign-out button; no session -> the login page.
async function showWho() {
  const me = await getJSON('/api/auth/me').catch(() => null);
  let who = document.getElementById('who');
  if (!who) {
    who = document.createElement('span');
    who.id = 'who';
    who.className = 'who';
    document.querySelector('.topbar').append(who);
  }
  who.replaceChildren();
  if (!me || !me.auth) return;
  if (!me.role) {
    if (!location.hash.startsWith('#/login')) location.hash = '#/login';
    return;
  }
  who.dataset.role = me.role;
  who.append(`${me.name} · ${me.role} `);
  const out = document.createElement('button');
  out.id = 'logout';
  out.textContent = 'Sign out';
  out.addEventListener('click', async () => { await postJSON('/api/auth/logout').catch(() => null); location.hash = '#/login'; showWho(); });
  who.append(out);
}

window.addEventListener('hashchange', route);
window.addEventListener('steerlab-auth', showWho);
showWho();
route();
pollHealth();
setInterval(pollHealth, 5000);
