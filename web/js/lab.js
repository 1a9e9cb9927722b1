// Pieces shared by the Learn pages (Runs, Run, Compare): number formatting, tables, and the
// gallery of paper figures (light-themed images on white cards, each with its caption).
import { el } from './format.js';

export const num = (v, d = 4) => (v === null || v === undefined ? '–' : (+v).toPrecision(d));

/** A table with a header row; cells may be strings, numbers or DOM nodes. */
export function table(headers, rows) {
  return el('table', { class: 'data' }, el('thead', {}, el('tr', {}, headers.map((h) => el('th', { scope: 'col' }, h)))),
    el('tbody', {}, rows.map((r) => el('tr', {}, r.map((c) => el('td', {}, c instanceof Node ? c : String(c ?? '–')))))));
}

const FORMAT_LABELS = { svg: 'SVG', pdf: 'PDF', png: 'PNG (300 dpi)' };

/** figures: [{name, title, caption, files}] (a figures.json manifest); src(file) -> URL.
 * downloads(f), if given: {format: URL} of the figure's files, shown as links under its caption. */
export function figureGallery(figures, src, downloads = null) {
  return el('div', { class: 'figs' }, figures.map((f) => el('figure', { 'data-figure': f.name },
    el('h3', {}, f.title),
    el('img', { src: src(`${f.name}.svg`), alt: `${f.title}: ${f.caption}`, loading: 'lazy' }),
    el('figcaption', {}, f.caption),
    downloads ? el('p', { class: 'fig-files' }, 'Download: ', Object.entries(downloads(f)).flatMap(([fmt, url], i) => [
      i ? ' · ' : '', el('a', { href: url, download: '', 'data-format': fmt, 'aria-label': `${f.title} as ${FORMAT_LABELS[fmt] || fmt}` },
        FORMAT_LABELS[fmt] || fmt)])) : null)));
}
