"""Real-time scheduling for the agent's loop thread (Linux ``SCHED_FIFO``).

On a small robot computer the camera tick shares two cores with whatever else runs there. With
``SCHED_FIFO`` the kernel runs the loop thread as soon as its sleep ends, ahead of every
normal-priority thread, so a busy neighbour cannot make it late by a whole frame. The loop sleeps
every tick, so it never takes a core for itself. Only the calling thread is changed: Zenoh's
threads, the encoder threads and the rest of the process keep their normal priority.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger("steerlab.agent")


def realtime_priority(priority: int) -> int:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1..99); returns the priority
    it got, or 0 (with one warning naming the fix) where the system refuses or lacks it."""
    setter = getattr(os, "sched_setscheduler", None)
    policy = getattr(os, "SCHED_FIFO", None)
    if setter is None or policy is None:
        log.warning("SCHED_FIFO is not available on this system; the loop runs at normal priority")
        return 0
    try:
        setter(0, policy, os.sched_param(priority))  # pid 0: the calling thread, on Linux
    except PermissionError:
        log.warning("SCHED_FIFO priority %d refused (needs CAP_SYS_NICE or an rtprio limit, e.g. "
                    "'ulimit -r %d' or LimitRTPRIO= in a systemd unit); the loop runs at normal priority",
                    priority, priority)  # fmt: skip
        return 0
    except OSError as exc:
        log.warning("SCHED_FIFO priority %d failed: %s; the loop runs at normal priority", priority, exc)
        return 0
    return priority
