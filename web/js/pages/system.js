// The System page: agents, the server and browsers drawn live as an SVG graph, with every key
// expression between them labelled with its rate, bandwidth, drops and decode errors
// (the ROS-graph view of the paper's Fig. 2). Data: GET /api/system, once a second. Below it,
// the data directory's disk use and integrity (storage_panel.js), and for operators, the access
// tokens (tokens.js).
import { getJSON } from '../api.js';
import { el, bits } from '../format.js';
import { tokenPanel } from '../tokens.js';
import { storagePanel } from '../storage_panel.js';

const NS = 'http://www.w3.org/2000/svg';
const W = 900;
const ROW = 170;

function svg(tag, attrs = {}, ...children) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  for (const c of children) e.append(c);
  return e;
}

function text(x, y, s, cls) {
  const t = svg('text', { x, y, class: cls || '' });
  t.textContent = s;
  return t;
}

function node(x, y, w, h, label, subs, kind, ok) {
  const g = svg('g', { class: `node ${kind} ${ok ? 'ok' : 'down'}`, transform: `translate(${x},${y})` });
  g.append(svg('rect', { x: -w / 2, y: -h / 2, width: w, height: h, rx: 10 }));
  g.append(text(0, -h / 2 + 26, label, 'label'));
  subs.forEach((s, i) => g.append(text(0, -h / 2 + 46 + 16 * i, s, 'sub')));
  return g;
}

function figures(e) {
  const out = [`${e.rate_hz.toFixed(1)} Hz`, bits(e.bandwidth_bps)];
  if (e.drops) out.push(`${e.drops} dropped`);
  if (e.decode_errors) out.push(`${e.decode_errors} undecodable`);
  return out.join(' · ');
}

const LANES = { frames: -40, state: 0, cmd: 40 };
const AX = 110; // agent column centre
const SX = 790; // server centre
const NODE_W = 190;

export function draw(data) {
  const agents = data.nodes.filter((n) => n.kind === 'agent');
  const height = Math.max(1, agents.length) * ROW + 40;
  const root = svg('svg', { viewBox: `0 0 ${W} ${height}`, id: 'system-graph', role: 'img', 'aria-label': 'system graph' });
  root.append(svg('defs', {}, svg('marker', { id: 'arrow', viewBox: '0 0 10 10', refX: 9, refY: 5, markerWidth: 7,
    markerHeight: 7, orient: 'auto-start-reverse' }, svg('path', { d: 'M0,0 L10,5 L0,10 z' }))));
  const server = data.nodes.find((n) => n.kind === 'server');
  const sy = height / 2;
  const rowY = {};
  agents.forEach((a, i) => { rowY[a.id] = 20 + ROW * i + ROW / 2; });
  const x1 = AX + NODE_W / 2 + 2;
  const x2 = SX - NODE_W / 2 - 2;

  for (const e of data.edges) {
    const toServer = e.target === server.id;
    const agentId = toServer ? e.source : e.target;
    if (rowY[agentId] === undefined) continue;
    const lane = LANES[e.kind] ?? 0;
    const ya = rowY[agentId] + lane;
    const yb = sy + lane * 0.6;
    const mid = (x1 + x2) / 2 + 80;
    const live = e.age_s !== null && e.age_s < 2;
    const cls = `edge ${e.kind} ${live ? 'live' : 'idle'}${e.drops || e.decode_errors ? ' lossy' : ''}`;
    const d = toServer ? `M${x1},${ya} C${mid},${ya} ${mid},${yb} ${x2},${yb}` : `M${x2},${yb} C${mid},${yb} ${mid},${ya} ${x1},${ya}`;
    root.append(svg('path', { d, class: cls, 'marker-end': 'url(#arrow)' }));
    const g = svg('g', { class: `edge-label ${e.kind}`, 'data-key': e.key });
    g.append(text(x1 + 14, ya - 6, `${toServer ? '→' : '←'} ${e.key}`, 'key'), text(x1 + 220, ya - 6, figures(e), 'fig'));
    root.append(g);
  }
  for (const a of agents) {
    const subs = a.alive
      ? [`${a.fps ?? '–'} fps · ${a.frames_dropped ?? 0} late`, a.stop_reason ? `stopped: ${a.stop_reason}` : 'moving']
      : [`offline for ${a.last_seen_s.toFixed(0)} s`];
    root.append(node(AX, rowY[a.id], NODE_W, 130, a.label, subs, 'agent', a.alive));
  }
  const srvSubs = [`zenoh ${(server.zenoh || []).join(', ')}`, server.recording ? 'recorder ready' : 'no recorder'];
  if (server.decode_errors) srvSubs.push(`${server.decode_errors} undecodable`);
  root.append(node(SX, sy, NODE_W, 130, server.label, srvSubs, 'server', true));
  return root;
}

function browsers(data) {
  const viewers = Object.values(data.viewers || {}).reduce((s, n) => s + n, 0);
  const ops = Object.entries(data.operators || {}).map(([r, n]) => `${n} drives ${r}`);
  return `${viewers} live viewer${viewers === 1 ? '' : 's'} (WebSocket)${ops.length ? ' · ' + ops.join(', ') : ' · nobody drives'}`;
}

function table(data) {
  const rows = data.edges.map((e) => el('tr', { 'data-key': e.key },
    el('td', {}, el('code', {}, e.key)), el('td', {}, `${e.source} → ${e.target}`),
    el('td', { class: 'num' }, e.rate_hz.toFixed(1)), el('td', { class: 'num' }, bits(e.bandwidth_bps)),
    el('td', { class: 'num' }, String(e.messages)), el('td', { class: 'num' + (e.drops ? ' warn' : '') }, String(e.drops)),
    el('td', { class: 'num' + (e.decode_errors ? ' bad' : '') }, String(e.decode_errors))));
  return el('table', { class: 'keys' },
    el('thead', {}, el('tr', {}, ...['key', 'direction', 'Hz', 'bandwidth', 'messages', 'drops', 'decode errors'].map((h) => el('th', {}, h)))),
    el('tbody', {}, rows));
}

export async function mount(root) {
  const graph = el('div', { class: 'graph' });
  const tbl = el('div', { class: 'table' });
  const note = el('p', { class: 'muted' });
  const web = el('p', { id: 'browsers' });
  const page = el('section', { class: 'page system' }, el('h1', {}, 'System'), graph, web, tbl, note, storagePanel());
  root.append(page);
  let stopped = false;
  async function refresh() {
    try {
      const data = await getJSON('/api/system');
      if (stopped) return;
      graph.replaceChildren(draw(data));
      tbl.replaceChildren(table(data));
      web.textContent = browsers(data);
      note.textContent = data.unattributed_decode_errors
        ? `${data.unattributed_decode_errors} undecodable messages on foreign keys` : 'Rates and bandwidth over the last 2 s.';
    } catch (e) {
      note.textContent = `cannot reach the server: ${e.message}`;
    }
  }
  await refresh();
  const tokens = await tokenPanel().catch((e) => el('p', { class: 'error' }, `cannot show the tokens: ${e.message}`));
  if (tokens && !stopped) page.append(tokens);
  const t = setInterval(refresh, 1000);
  return () => { stopped = true; clearInterval(t); };
}
