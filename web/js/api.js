// Small helpers over the server's JSON API and WebSockets. Every page uses these, so that
// error handling and URLs live in one place.

export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === 'string' ? detail : JSON.stringify(detail));
    this.status = status;
  }
}

async function request(method, path, body) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const res = await fetch(path, init);
  if (res.status === 401 && !location.hash.startsWith('#/login')) {
    // Not signed in (or the session ended): the login page, then back here.
    location.hash = '#/login';
  }
  const text = await res.text();
  const data = text ? JSON.parse(text) : null;
  if (!res.ok) throw new ApiError(res.status, (data && data.detail) || res.statusText);
  return data;
}

export const getJSON = (path) => request('GET', path);
export const postJSON = (path, body = {}) => request('POST', path, body);
export const deleteJSON = (path) => request('DELETE', path);

/** Absolute ws:// (or wss://) URL for a server path. */
export function wsURL(path) {
  const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
  return `${proto}//${location.host}${path}`;
}

/** Wall-clock time in milliseconds with sub-millisecond resolution. */
export const nowMs = () => performance.timeOrigin + performance.now();
