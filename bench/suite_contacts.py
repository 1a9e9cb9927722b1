"""Where the collisions of a kept closed-loop result touched the robot, from its episodes' traces.

Results kept before episodes recorded their contacts (``server.closedloop.contacts``) still have
every tick's pose. This script finds each collision onset in ``<result>/episodes/*.json``,
estimates the contact point as the nearest solid point on a ring 2 cm outside the chassis at that
tick (a point farther than 5 cm counts as a person), and applies the same look-back as a live
episode: the bearing off the heading and how long before the contact the camera last had the point
in view. It prints one JSON line per contact a driver drove into, then the summary per driver.

Usage: ``python bench/suite_contacts.py <data>/closedloop/<result>``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

RING_GAP_M = 0.02
PERSON_GAP_M = 0.05


def episode_contacts(path: Path) -> tuple[str, list[dict[str, Any]]]:
    """The episode's driver name (from its file name) and its contacts, as a live episode keeps them."""
    import numpy as np

    from robot_agent.sim.robot import CHASSIS_RADIUS
    from robot_agent.sim.world import SimWorld
    from server.closedloop import contacts

    r = json.loads(path.read_text())["result"]
    ticks = [SimpleNamespace(**t) for t in r["ticks"]]
    onsets = [i for i in range(1, len(ticks)) if ticks[i].collisions > ticks[i - 1].collisions]
    driver = path.stem.split("-", 1)[1].rsplit("-", 2)[0]
    out: list[dict[str, Any]] = []
    if not onsets:
        return driver, out
    world = SimWorld(r["preset"], r["seed"])
    try:
        bearings = np.radians(np.arange(0.0, 360.0, 0.5))
        for i in onsets:
            t = ticks[i]
            ring = np.stack([t.x + (CHASSIS_RADIUS + RING_GAP_M) * np.cos(t.yaw + bearings),
                             t.y + (CHASSIS_RADIUS + RING_GAP_M) * np.sin(t.yaw + bearings)], axis=1)
            sdf = world.layout.sdf(ring)
            k = int(np.argmin(sdf))
            hit = "solid" if sdf[k] < PERSON_GAP_M else "person"
            c = contacts.describe({"contact_xy": (float(ring[k, 0]), float(ring[k, 1])), "pose": (t.x, t.y, t.yaw), "hit": hit},
                                  ticks[i - 1].driver, t.t, ticks[:i], layout=world.layout)
            out.append({**c, "episode": path.stem, "preset": r["preset"], "seed": r["seed"]})
    finally:
        world.close()
    return driver, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", type=Path, help="a closed-loop result folder (it holds episodes/)")
    args = ap.parse_args()
    from server.closedloop import contacts

    by_driver: dict[str, list[dict[str, Any]]] = {}
    for path in sorted((args.result / "episodes").glob("*.json")):
        driver, found = episode_contacts(path)
        by_driver.setdefault(driver, []).extend(found)
        for c in found:
            if c["driver"] != "safety":
                print(json.dumps(c))
    print(json.dumps({"result": str(args.result), "method": "contact point estimated from the pose trace",
                      "drivers": {d: contacts.summarize(cs) for d, cs in by_driver.items()}}))


if __name__ == "__main__":
    main()
