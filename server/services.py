"""The server's long-lived parts, built and torn down by the app's lifespan.

:func:`open_services` builds everything from a :class:`~server.settings.Settings`: the data
directory, the catalog, the recorder (recovering files a crash left unfinished; dataset
deletions a crash cut short are finished or undone too), the Zenoh
bridge, the control loop, the job queue (every background process: training, evaluation,
reports, exports, dataset builds, closed-loop evaluations), the model pushes, the curation
library and the allocator trim thread. Nothing else creates a long-lived part: routes reach
them through :class:`Services`. :func:`close_services` undoes it all in the order that keeps
the robot safe: stop every robot first, then pushes, recordings and jobs, then Zenoh.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from server.catalog.db import Catalog
from server.curate.import_progress import ImportProgress
from server.curate.library import Library
from server.datasets.delete import recover as recover_deletions
from server.jobs import JobQueue
from server.link.bridge import ZenohBridge
from server.link.control import ControlHub
from server.link.live import DepthCache
from server.link.model_push import DeployManager
from server.link.topology import Topology
from server.memory import Trimmer, tune_allocator
from server.recording import RecordingManager
from server.settings import DataDir, Settings

if TYPE_CHECKING:
    from server.foxglove_live import FoxgloveLive

log = logging.getLogger(__name__)


@dataclass
class Services:
    """What routes reach through ``request.app.state.services``; :func:`close_services` closes all of it."""

    settings: Settings
    paths: DataDir
    catalog: Catalog
    recorder: RecordingManager
    bridge: ZenohBridge
    topology: Topology
    control: ControlHub
    depth: DepthCache
    jobs: JobQueue
    deploys: DeployManager
    library: Library
    trimmer: Trimmer
    recovered: list[str] = field(default_factory=list)
    started_at: float = field(default_factory=time.time)
    live_viewers: dict[str, int] = field(default_factory=dict)
    # live and control sockets open per user (server.routes.admit_robot_socket)
    user_sockets: dict[str, int] = field(default_factory=dict)
    watch: asyncio.Task[None] | None = None
    # robot id -> the last recording the server ended by itself (robot lost, disk full...)
    recording_ended: dict[str, dict[str, Any]] = field(default_factory=dict)
    foxglove: FoxgloveLive | None = None  # while settings.foxglove_port asks for it
    imports: ImportProgress = field(default_factory=ImportProgress)  # imports in flight, for their progress bars


def _make_foxglove(settings: Settings, bridge: ZenohBridge) -> FoxgloveLive | None:
    """The Foxglove live server fed from the bridge, when ``settings.foxglove_port`` asks for it."""
    if settings.foxglove_port is None:
        return None
    from server.foxglove_live import FoxgloveLive

    try:
        live = FoxgloveLive(settings.foxglove_port).start()
    except Exception:  # noqa: BLE001 - e.g. the port is taken: driving and recording come up regardless
        log.exception("Foxglove live failed to start on 127.0.0.1:%s", settings.foxglove_port)
        return None
    bridge.add_frame_listener(live.on_frameset)
    bridge.add_state_listener(live.on_state)
    bridge.add_command_listener(live.on_command)
    return live


async def open_services(settings: Settings) -> Services:
    """Build and start everything; call on the event loop (from the app's lifespan)."""
    tune_allocator(settings.malloc_arena_max)  # before Zenoh's and the recorder's threads
    # Recordings hold camera video: what the server (and its jobs) write is the owner's only.
    os.umask(0o077)
    paths = settings.paths.ensure()
    catalog = Catalog(paths.catalog)
    recorder = RecordingManager(paths, catalog, queue_size=settings.recorder_queue)
    recovered = list(recorder.recover_unfinished())
    if recovered:
        log.warning("recovered %d unfinished recording(s): %s", len(recovered), recovered)
    try:
        for line in recover_deletions(paths, catalog):  # dataset deletions a crash cut short
            log.warning("%s", line)
    except OSError as exc:  # a trashed folder that cannot be moved must not keep the server down
        log.error("could not recover the dataset trash in %s: %s", paths.trash, exc)
    topology = Topology()
    bridge = ZenohBridge(settings.zenoh, topology, recorder)
    control = ControlHub(bridge.send_command, settings.command_rate_hz, settings.operator_timeout_s,
                         known=lambda rid: any(r.robot_id == rid for r in bridge.list_robots()))
    bridge.add_frame_listener(lambda rid, fs, _ns: control.on_applied(rid, fs.applied.seq, "frame"))
    bridge.add_state_listener(control.on_state)
    loop = asyncio.get_running_loop()
    try:
        bridge.start(loop)
    except Exception:
        recorder.close()
        catalog.close()
        raise
    control.start()
    jobs = JobQueue(catalog, paths, max_parallel=settings.max_parallel_jobs)
    jobs.start()
    services = Services(settings, paths, catalog, recorder, bridge, topology, control, DepthCache(), jobs,
                        DeployManager(lambda: bridge.session, paths.runs), Library(paths, catalog), Trimmer().start(),
                        recovered=recovered, foxglove=_make_foxglove(settings, bridge))
    services.watch = asyncio.create_task(_watch(services), name="robot-watch")
    log.info("server up: data in %s, zenoh %s", paths.root, settings.zenoh.listen or settings.zenoh.connect)
    return services


async def close_services(services: Services) -> None:
    """Stop robots, then pushes, recordings and jobs, then close Zenoh and the catalog.

    Every step runs even if an earlier one fails (each failure is logged); the first failure is
    raised at the end.
    """
    errors: list[BaseException] = []

    async def step(name: str, fn: Callable[[], Any], *, blocking: bool = False) -> None:
        try:
            result = await asyncio.to_thread(fn) if blocking else fn()
            if asyncio.iscoroutine(result):
                await result
        except Exception as exc:  # noqa: BLE001 - shut down the rest, raise the first at the end
            log.exception("closing %s failed", name)
            errors.append(exc)

    s = services
    await step("trim thread", s.trimmer.stop)
    if s.foxglove is not None:
        await step("Foxglove live", s.foxglove.close, blocking=True)
    if s.watch is not None:
        s.watch.cancel()
        await asyncio.gather(s.watch, return_exceptions=True)
    # Jobs get SHUTDOWN_JOB_GRACE_S to checkpoint while recordings close (both on threads, at
    # once), so Ctrl-C ends within a few seconds whatever runs; a job is requeued either way.
    jobs = asyncio.ensure_future(step("job queue", lambda: s.jobs.stop(SHUTDOWN_JOB_GRACE_S + 1.0, SHUTDOWN_JOB_GRACE_S),
                                      blocking=True))
    await step("control", s.control.close)
    await step("model pushes", s.deploys.close, blocking=True)
    await step("recorder", s.recorder.close, blocking=True)
    await jobs
    await step("curation library", s.library.close)
    # Zenoh's close blocks while it flushes; keep it off the loop.
    await step("zenoh", s.bridge.close, blocking=True)
    await step("catalog", s.catalog.close)
    if errors:
        raise errors[0]


SHUTDOWN_JOB_GRACE_S = 1.5


WATCH_PERIOD_S = 0.1


async def _watch(services: Services) -> None:
    """Notice robots that vanish and recordings that fail, and act (on the event loop).

    A robot is *lost* when its liveliness token is gone (its process died or its Zenoh session
    closed) or no State came for ``robot_lost_s`` (a cut network: Zenoh's lease takes seconds
    to notice). Then the server stops driving it, so that it does not drive off again by
    itself when the link comes back, and its recording gets a ``robot_lost`` event; when
    States flow again, a ``robot_back`` event with the time lost (the frames lost show up as
    the usual ``gap``). A recording whose robot stays lost for ``recording_lost_timeout_s``, or
    whose writer failed (disk full), is stopped: the file is finished or recovered, and
    ``services.recording_ended`` keeps why for the UI and the API.
    """
    lost_since: dict[str, float] = {}
    while True:
        await asyncio.sleep(WATCH_PERIOD_S)
        try:
            await _watch_tick(services, lost_since, time.time())
        except Exception:  # noqa: BLE001 - the watch must keep watching
            log.exception("robot watch tick failed")


async def _watch_tick(services: Services, lost_since: dict[str, float], now: float) -> None:
    s, rec = services.settings, services.recorder
    for robot in services.bridge.list_robots():
        rid = robot.robot_id
        # A robot just seen (token first, State a moment later) is not lost yet, and neither is
        # one whose token just came back: an agent restarted after a crash gets robot_lost_s from
        # its new token to send its first State, whatever the old process last sent.
        heard = max(t for t in (robot.state_received, robot.alive_since, robot.first_seen) if t is not None)
        stale = now - heard > s.robot_lost_s
        lost = not robot.alive or stale
        if lost and rid not in lost_since:
            lost_since[rid] = now
            reason = "liveliness" if not robot.alive else "state_timeout"
            log.warning("robot %s lost (%s)", rid, reason)
            ch = services.control.channels.get(rid)
            if ch is not None and ch.going:
                services.control.estop(rid, reason="robot_lost")
            _, fs, _ = robot.latest.get()
            rec.mark(rid, {"type": "robot_lost", "reason": reason, "last_seq": None if fs is None else fs.seq})
        elif not lost and rid in lost_since:
            gone = now - lost_since.pop(rid)
            log.warning("robot %s back after %.1f s", rid, gone)
            rec.mark(rid, {"type": "robot_back", "lost_s": round(gone, 3)})
        status = rec.status(rid)
        if status is None:
            continue
        why = None
        if status.get("error"):
            why = f"recording failed: {status['error']}"
        elif rid in lost_since and now - lost_since[rid] > s.recording_lost_timeout_s:
            why = f"robot lost for more than {s.recording_lost_timeout_s:g} s"
        if why is not None:
            log.error("stopping the recording of %s: %s", rid, why)
            rec.mark(rid, {"type": "ended", "reason": why})
            try:
                row = await asyncio.to_thread(rec.stop, rid)
            except Exception as exc:  # noqa: BLE001 - e.g. a stuck writer; recovered at next start
                row = {"session_id": status["session_id"], "error": str(exc)}
            services.recording_ended[rid] = {"reason": why, "at": now, "session": row}
