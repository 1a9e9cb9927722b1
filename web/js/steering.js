// The steering levels, their histogram keys, the speed and the keyboard, as the server defines
// them (GET /api/steering): the UI keeps no copy. Fetched once per page load.
import { getJSON } from './api.js';

let loading = null;

/** The server's steering description: {levels: [{index, angular, key}], angular_step, linear_speed, keyboard}. */
export function steering() {
  if (!loading) loading = getJSON('/api/steering').catch((e) => { loading = null; throw e; });
  return loading;
}

/** The histogram keys ("-0.3".."0.3"), hardest right turn first. */
export async function levelKeys() {
  return (await steering()).levels.map((lv) => lv.key);
}
