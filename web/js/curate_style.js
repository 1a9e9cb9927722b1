// Styles of the curation pages (sessions, session viewer, datasets), injected once, so that
// they live with the pages that use them and the shared stylesheet stays small.
const CSS = `
.cur-toolbar { display: flex; gap: 0.5rem; align-items: center; flex-wrap: wrap; margin-bottom: 0.75rem; }
.cur-toolbar input[type=search], .cur-toolbar input[type=number], .cur-form input {
  font: inherit; color: var(--text); background: var(--panel); border: 1px solid var(--line); border-radius: 6px;
  padding: 0.3rem 0.5rem; }
.cur-toolbar .spacer { flex: 1; }
table.cur { width: 100%; border-collapse: collapse; font-size: 0.9rem; }
table.cur th, table.cur td { text-align: left; padding: 0.3rem 0.45rem; border-bottom: 1px solid var(--line); vertical-align: middle; }
table.cur th { color: var(--muted); font-weight: 500; cursor: pointer; user-select: none; }
table.cur td.num, table.cur th.num { text-align: right; font-variant-numeric: tabular-nums; }
table.cur tr.row:hover { background: #1f2730; cursor: pointer; }
table.cur img.thumb { width: 64px; height: 64px; object-fit: cover; border-radius: 4px; display: block; background: #000; }
.flag { font-size: 0.72rem; padding: 0.1rem 0.4rem; border-radius: 999px; background: #5b4a1a; color: var(--warn); }
.flag.bad { background: #5a2a2c; color: var(--bad); }
svg.hist { display: block; }
svg.hist rect.bar { fill: var(--accent); }
svg.hist rect.bar.after { fill: var(--ok); }
svg.hist text { fill: var(--muted); font-size: 9px; text-anchor: middle; }
.viewer { display: grid; grid-template-columns: 1fr 1fr; gap: 0.6rem; }
.viewer figure { margin: 0; background: #000; border: 1px solid var(--line); border-radius: 8px; overflow: hidden; position: relative; }
.viewer img { display: block; width: 100%; aspect-ratio: 1 / 1; object-fit: contain; background: #000; }
.viewer figure.removed::after { content: "removed by an edit"; position: absolute; inset: auto 0 0 0; background: #5a2a2ccc;
  color: #fff; font-size: 0.8rem; padding: 0.2rem 0.5rem; }
.viewer figcaption { font-size: 0.8rem; color: var(--muted); padding: 0.25rem 0.5rem; }
.transport { display: flex; gap: 0.5rem; align-items: center; margin: 0.6rem 0; flex-wrap: wrap; }
.transport .pos { font-variant-numeric: tabular-nums; min-width: 16rem; }
canvas.timeline { display: block; width: 100%; height: 150px; background: var(--panel); border: 1px solid var(--line);
  border-radius: 8px; cursor: crosshair; touch-action: none; }
.legend { display: flex; gap: 1rem; font-size: 0.78rem; color: var(--muted); margin: 0.25rem 0 0.5rem; flex-wrap: wrap; }
.legend i { display: inline-block; width: 0.8rem; height: 0.5rem; margin-right: 0.3rem; border-radius: 2px; }
.editbar { display: flex; gap: 0.5rem; align-items: center; flex-wrap: wrap; margin: 0.5rem 0; }
.editbar .sel { font-variant-numeric: tabular-nums; color: var(--muted); }
ul.edits { list-style: none; padding: 0; margin: 0.4rem 0; font-size: 0.9rem; }
ul.edits li { padding: 0.25rem 0.4rem; border-left: 3px solid var(--line); margin-bottom: 0.2rem; background: var(--panel); }
ul.edits li.trim { border-color: var(--muted); }
ul.edits li.exclude { border-color: var(--bad); }
ul.edits li.relabel { border-color: var(--warn); }
ul.edits li.superseded { opacity: 0.5; }
.cur-error { color: var(--bad); min-height: 1.3em; }
.cur-grid { display: grid; grid-template-columns: 1fr 1fr; gap: 1rem; }
.cur-panel { background: var(--panel); border: 1px solid var(--line); border-radius: 8px; padding: 0.6rem 0.8rem; }
.cur-panel h2 { font-size: 1rem; margin: 0 0 0.5rem; }
.cur-form label { display: flex; gap: 0.5rem; align-items: center; margin: 0.3rem 0; }
.cur-form .sessions-pick { max-height: 14rem; overflow: auto; border: 1px solid var(--line); border-radius: 6px; padding: 0.3rem; }
progress { width: 100%; height: 0.9rem; }
@media (max-width: 800px) { .viewer, .cur-grid { grid-template-columns: 1fr; } }
`;

export function useCurateStyle() {
  if (document.getElementById('curate-style')) return;
  const style = document.createElement('style');
  style.id = 'curate-style';
  style.textContent = CSS;
  document.head.append(style);
}
