"""How much of the expert's steering can one camera frame explain? Full view against camera view.

The sim expert (:mod:`robot_agent.sim.expert`) normally plans with the whole layout and every
person. A policy that reads one frame sees only the camera's 65 degrees. This script drives the
episodes of a closed-loop suite without rendering (geometry and physics only, the suite's loop
rate, the expert's default reaction delay and noise) and measures two things:

1. **Agreement.** While the full-view expert drives, the camera-view expert plans from the same
   pose and the same last level at every tick. The share of ticks where the two pick the same
   level, overall, per world kind and per full-view level, is an upper bound on how well a
   one-frame policy can copy the full-view expert (people's velocities aside).
2. **Driving.** The camera-view expert drives the same episodes alone: collisions per 100 m with
   exact 95 % Poisson intervals, against the full-view expert's. If it stays clear, its labels
   are a teacher a one-frame policy can in principle match. Each collision is listed with its
   episode, sim time, pose, the level applied and the geom it hit.

``--view camera-memory`` (or ``--memory S``) gives the camera view a memory of what it saw over the
last seconds, to ask how many of its collisions are corners that left the frame; ``--drive-only``
skips the full view's drive and the agreement.

Usage: ``python bench/expert_view.py [--suite standard] [--episodes N] [--worlds office,...] [--fov DEG]
[--view camera|camera-memory] [--memory S] [--drive-only]``.
Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter, defaultdict
from typing import Any


def _drive(preset: str, seed: int, seconds: float, rate_hz: float, view: str, shadow: bool,
           fov_deg: float, camera_view: str = "camera", memory_s: float | None = None) -> dict[str, Any]:
    """One episode driven by the expert with ``view``; with ``shadow``, ``camera_view``'s plans beside."""
    from robot_agent.sim.expert import LINEAR, ExpertDriver
    from robot_agent.sim.world import SimWorld

    world = SimWorld(preset, seed)
    driver = ExpertDriver(world, seed=seed, view=view, fov_deg=fov_deg, memory_s=None if view == "full" else memory_s)
    camera = ExpertDriver(world, seed=seed, view=camera_view, fov_deg=fov_deg, memory_s=memory_s) if shadow else None
    pairs: Counter[tuple[float, float]] = Counter()
    hits: list[dict[str, Any]] = []
    try:
        for _ in range(int(round(seconds * rate_hz))):
            previous = driver._planned  # noqa: SLF001 - the same last level for both plans
            t = world.sim_time
            angular = driver.decide(t)
            if camera is not None:
                pairs[(driver._planned, camera.plan(previous))] += 1  # noqa: SLF001
            world.set_command(LINEAR, angular)
            before = world.collisions
            world.advance(1.0 / rate_hz)
            if world.collisions > before:  # what it ran into, where and when
                x, y, yaw = world.pose()
                hits.append({"world": preset, "seed": seed, "t_s": round(world.sim_time, 2), "hit": world.last_hit,
                             "x": round(x, 2), "y": round(y, 2), "yaw": round(yaw, 2), "angular": angular})
        return {"world": preset, "seed": seed, "collisions": world.collisions, "distance_m": world.odometer_m,
                "pairs": pairs, "hits": hits}
    finally:
        world.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="standard")
    ap.add_argument("--episodes", type=int, default=0, help="only the first N episodes (0: all)")
    ap.add_argument("--worlds", default="", help="comma list: only the suite's episodes in these world kinds")
    ap.add_argument("--fov", type=float, default=None, help="the camera view's field of view in degrees "
                    "(default: the robot camera's); wider asks what a wider camera would avoid")
    ap.add_argument("--view", choices=("camera", "camera-memory"), default="camera",
                    help="the one-frame view measured against the full one")
    ap.add_argument("--memory", type=float, default=None,
                    help="seconds the camera view remembers what it saw (default: the view's own)")
    ap.add_argument("--drive-only", action="store_true", help="skip the full view's drive and the agreement")
    args = ap.parse_args()

    from robot_agent.sim.robot import CAMERA_FOV_DEG
    from server.closedloop.intervals import rate_per_100m
    from server.closedloop.suite import get_suite

    fov = CAMERA_FOV_DEG if args.fov is None else args.fov
    suite = get_suite(args.suite)
    kinds = {w for w in args.worlds.split(",") if w}
    pairs = [p for p in suite.pairs if not kinds or p[0] in kinds][: args.episodes or None]
    out: dict[str, Any] = {"suite": suite.tag, "episodes": len(pairs), "seconds": suite.seconds,
                           "rate_hz": suite.rate_hz, "camera_fov_deg": fov, "camera_view": args.view,
                           "memory_s": args.memory, "load_avg_start": os.getloadavg(), "rendering": False}
    t0 = time.perf_counter()
    agree: dict[str, Counter[tuple[float, float]]] = defaultdict(Counter)
    drives: dict[str, list[dict[str, Any]]] = {"full": [], "camera": []}
    if args.drive_only:
        del drives["full"]
    for preset, seed in pairs:
        if not args.drive_only:
            full = _drive(preset, seed, suite.seconds, suite.rate_hz, "full", shadow=True, fov_deg=fov,
                          camera_view=args.view, memory_s=args.memory)
            agree[preset].update(full["pairs"])
            agree["all"].update(full["pairs"])
            drives["full"].append(full)
        drives["camera"].append(_drive(preset, seed, suite.seconds, suite.rate_hz, args.view, shadow=False, fov_deg=fov,
                                       memory_s=args.memory))

    def share(c: Counter[tuple[float, float]]) -> float:
        n = sum(c.values())
        return round(sum(v for (a, b), v in c.items() if a == b) / n, 4) if n else float("nan")

    out["agreement"] = {} if args.drive_only else {k: {"ticks": sum(c.values()), "same_level": share(c),
                            "same_side": round(sum(v for (a, b), v in c.items() if (a > 0) == (b > 0) and (a < 0) == (b < 0))
                                               / max(1, sum(c.values())), 4)}
                        for k, c in sorted(agree.items())}
    levels = sorted({a for a, _ in agree["all"]})
    out["agreement_by_full_level"] = {
        f"{a:+.1f}": {"ticks": sum(v for (x, _), v in agree["all"].items() if x == a),
                      "same_level": round(agree["all"][(a, a)] / max(1, sum(v for (x, _), v in agree["all"].items() if x == a)), 4)}
        for a in levels}
    out["confusion_full_vs_camera"] = {f"{a:+.1f}->{b:+.1f}": v for (a, b), v in sorted(agree["all"].items())}
    for view, eps in drives.items():
        k, dist = sum(e["collisions"] for e in eps), sum(e["distance_m"] for e in eps)
        by_world: dict[str, Any] = {}
        for w in sorted({e["world"] for e in eps}):
            we = [e for e in eps if e["world"] == w]
            by_world[w] = rate_per_100m(sum(e["collisions"] for e in we), sum(e["distance_m"] for e in we))
        out[f"drive_{view}"] = {"collisions": k, "distance_m": round(dist, 2), "per_100m": rate_per_100m(k, dist),
                                "collision_free_episodes": sum(e["collisions"] == 0 for e in eps),
                                "by_world": by_world, "hits": [h for e in eps for h in e["hits"]]}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["load_avg_end"] = os.getloadavg()
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
