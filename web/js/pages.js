// The page registry: hash route name -> title and module. Each module exports
// `async function mount(root, ctx)` and may return a cleanup function.
export const PAGES = [
  { name: 'drive', title: 'Drive', load: () => import('./pages/drive.js') },
  { name: 'system', title: 'System', load: () => import('./pages/system.js') },
];

export const DEFAULT_PAGE = 'drive';
