// The page registry: hash route name -> title and module. Each module exports
// `async function mount(root, ctx)` and may return a cleanup function. `nav: false` keeps a
// detail page (reached by ctx.navigate) out of the top bar.
export const PAGES = [
  { name: 'drive', title: 'Drive', load: () => import('./pages/drive.js') },
  { name: 'sessions', title: 'Sessions', load: () => import('./pages/sessions.js') },
  { name: 'session', title: 'Session', nav: false, load: () => import('./pages/session.js') },
  { name: 'datasets', title: 'Datasets', load: () => import('./pages/datasets.js') },
  { name: 'runs', title: 'Runs', load: () => import('./pages/runs.js') },
  { name: 'run', title: 'Run', nav: false, load: () => import('./pages/run.js') },
  { name: 'compare', title: 'Compare', nav: false, load: () => import('./pages/compare.js') },
  { name: 'deploy', title: 'Deploy', load: () => import('./pages/deploy.js') },
  { name: 'system', title: 'System', load: () => import('./pages/system.js') },
];

export const DEFAULT_PAGE = 'drive';
