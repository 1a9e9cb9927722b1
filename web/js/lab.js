// Pieces shared by the Learn pages (Runs, Run, Compare): number formatting, tables, and the
// gallery of paper figures (light-themed images on white cards, each with its caption).
import { el } from './format.js';

export const num = (v, d = 4) => (v === null || v === undefined ? '–' : (+v).toPrecision(d));

/** A table with a header row; cells may be strings, numbers or DOM nodes. */
export function table(headers, rows) {
  return el('table', { class: 'data' }, el('thead', {}, el('tr', {}, headers.map((h) => el('th', { scope: 'col' }, h)))),
    el('tbody', {}, rows.map((r) => el('tr', {}, r.map((c) => el('td', {}, c instanceof Node ? c : String(c ?? '–')))))));
}

/** figures: [{name, title, caption, files}] (a figures.json manifest); src(file) -> URL. */
export function figureGallery(figures, src) {
  return el('div', { class: 'figs' }, figures.map((f) => el('figure', { 'data-figure': f.name },
    el('h3', {}, f.title),
    el('img', { src: src(`${f.name}.svg`), alt: `${f.title}: ${f.caption}`, loading: 'lazy' }),
    el('figcaption', {}, f.caption))));
}
