"""Record a synthetic session through the real recorder, for curation tests and benchmarks.

Frames come from :mod:`server.synthetic.framesets` (realistic JPEG/PNG sizes); commands sent at
20 Hz and states at 10 Hz are interleaved as the live server would, with a collision and a
watchdog stop in the middle, so that the viewer has something to mark.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from robot_agent.protocol import AppliedCommand, Command, Mode, State
from server.catalog.db import Catalog
from server.settings import DataDir


def record_session(
    paths: DataDir,
    catalog: Catalog,
    n_frames: int = 90,
    *,
    robot_id: str = "sim1",
    seed: int = 0,
    distinct: int | None = 12,
    labels: Sequence[float] | None = None,
    modes: Sequence[Mode] | None = None,
    linear: Sequence[float] | None = None,
    world: str = "empty_room",
    rate_hz: float = 30.0,
    t0_ns: int = 1_700_000_000_000_000_000,
    drop: Sequence[int] = (),
) -> str:
    """Record ``n_frames`` framesets (labels cycling through the levels, or ``labels``; drive modes
    ``modes``, teleop by default; forward speeds ``linear``, 0.1 m/s by default); return the session id.
    Frames whose index is in ``drop`` never reach the recorder, as if lost on the way (a loss gap)."""
    from server.recording import RecordingManager
    from server.synthetic.framesets import framesets

    rec = RecordingManager(paths, catalog, queue_size=n_frames * 4 + 64)
    sid = rec.start(robot_id, {"operator": "test", "world": world, "seed": seed})
    period = int(1e9 / rate_hz)
    fsets = framesets(n_frames, seed=seed, t0_ns=t0_ns, rate_hz=rate_hz, distinct=distinct)
    collisions = 0
    cmd_seq = 0
    dropped = set(drop)
    for i, fs in enumerate(fsets):
        if labels is not None or modes is not None or linear is not None:
            a = fs.applied
            angular = a.angular if labels is None else float(labels[i])
            lin = a.linear if linear is None else float(linear[i])
            fs = replace(fs, applied=AppliedCommand(a.seq, lin, angular, a.mode if modes is None else modes[i]))
        t = fs.capture_ns
        # two commands per frame at 30 fps is ~ the 20 Hz resend rate, close enough for a sample
        if i % 3 != 2:
            cmd_seq += 1
            rec.on_command_sent(robot_id, Command(cmd_seq, t - period // 2, 0.1, fs.applied.angular, Mode.TELEOP, "server"))
        if i not in dropped:
            rec.on_frameset(robot_id, fs, t + 5_000_000)
        if i % 3 == 0:
            hit = i == n_frames // 2
            collisions += int(hit)
            stop = "cmd_timeout" if i == (2 * n_frames) // 9 * 3 else None
            rec.on_state(robot_id, State(robot_id=robot_id, stamp_ns=t, mode="teleop", applied=fs.applied.to_dict(),
                                         collisions=collisions, in_collision=hit, watchdog_ok=stop is None,
                                         stop_reason=stop))
    rec.stop(robot_id)
    return sid
