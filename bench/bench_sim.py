"""Benchmark the simulator: full sim step, render only, step only, per preset.

The full step is what the agent loop does per tick: ``drive.advance(1/30)`` then
``camera.capture()`` (one RGB-D render at 240x240 plus the D415 noise model). The
baseline renders the same frame the straightforward way, with ``mujoco.Renderer``
(one pass for color, a second with ``enable_depth_rendering()`` for depth), in the same
run. Prints one JSON object.

    python bench/bench_sim.py [--frames 600] [--presets office crowd]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Callable

import numpy as np

from robot_agent.sim import build_sim
from robot_agent.sim.render import load_mujoco


def _rate(fn: Callable[[], object], frames: int, warmup: int = 30) -> dict[str, float]:
    """Calls per second of wall time, per-call wall percentiles, and CPU ms per call.

    On a shared machine the mean rate moves with other jobs' load; the median per-call
    time and the CPU time (all threads of this process) are steadier.
    """
    for _ in range(warmup):
        fn()
    times = np.empty(frames)
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(frames):
        t = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    p50, p90 = np.percentile(times, [50, 90]) * 1000
    return {"fps": round(frames / wall, 1), "fps_at_median": round(1000 / p50, 1), "p50_ms": round(p50, 3),
            "p90_ms": round(p90, 3), "cpu_ms_per_frame": round(1000 * cpu / frames, 3)}


def bench_preset(preset: str, frames: int) -> dict[str, object]:
    """Full step, its parts, and the two-pass mujoco.Renderer baseline for one preset."""
    mj = load_mujoco()
    camera, drive, world = build_sim(preset, seed=0)
    k = [0]

    def steer() -> None:
        k[0] += 1
        drive.apply(0.1, 0.1 if (k[0] // 90) % 2 else -0.1)  # wander, do not park at a wall

    def full() -> None:
        steer()
        drive.advance(1 / 30)
        camera.capture()

    def step_only() -> None:
        steer()
        drive.advance(1 / 30)

    rgb_z = world.render()

    def noise_only() -> None:
        camera.noise.color(rgb_z[0])
        camera.noise.depth_mm(rgb_z[1])

    out: dict[str, object] = {
        "full_step": _rate(full, frames),
        "render_only": _rate(world.render, frames),
        "noise_only": _rate(noise_only, frames),
        "step_only": _rate(step_only, frames),
    }
    baseline = mj.Renderer(world.model, world.height, world.width)

    def two_pass() -> None:
        baseline.update_scene(world.data, "d415")
        baseline.disable_depth_rendering()
        baseline.render()
        baseline.enable_depth_rendering()
        baseline.render()

    out["baseline_renderer_two_pass"] = _rate(two_pass, frames)
    baseline.close()
    out["render_only_again"] = _rate(world.render, frames)  # same machine state as the baseline
    out["step_only"]["realtime_factor"] = round(out["step_only"]["fps"] / 30.0, 1)  # type: ignore[index]
    out["sim_time_s"] = round(world.sim_time, 2)
    camera.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--presets", nargs="+", default=["empty_room", "office", "crowd"])
    args = ap.parse_args()
    mj = load_mujoco()
    result: dict[str, object] = {
        "bench": "sim",
        "frames": args.frames,
        "size": "240x240",
        "mujoco": mj.__version__,
        "gl": os.environ.get("MUJOCO_GL"),
        "cpus": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "loadavg_start": [round(x, 2) for x in os.getloadavg()],
        "presets": {p: bench_preset(p, args.frames) for p in args.presets},
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
