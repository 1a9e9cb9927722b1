"""The server's long-lived parts, built and torn down by the app's lifespan.

:func:`open_services` builds everything from a :class:`~server.settings.Settings`: the data
directory, the catalog, the recorder (recovering files a crash left unfinished), the Zenoh
bridge and the control loop. :func:`close_services` undoes it in the order that keeps the
robot safe: stop every robot first, then close recordings, then Zenoh.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from server.bridge import ZenohBridge
from server.catalog.db import Catalog
from server.control import ControlHub
from server.live import DepthCache
from server.settings import DataDir, Settings
from server.topology import Topology

log = logging.getLogger(__name__)


@dataclass
class Services:
    """What routes reach through ``request.app.state.services``."""

    settings: Settings
    paths: DataDir
    catalog: Catalog
    recorder: Any
    bridge: ZenohBridge
    topology: Topology
    control: ControlHub
    depth: DepthCache
    jobs: Any = None
    recovered: list[str] = field(default_factory=list)
    started_at: float = field(default_factory=time.time)
    live_viewers: dict[str, int] = field(default_factory=dict)


def _make_recorder(paths: DataDir, catalog: Catalog, settings: Settings) -> Any:
    """The RecordingManager, or None (logged) while the recording package lacks one."""
    try:
        from server.recording import RecordingManager
    except ImportError as exc:
        log.warning("recording is unavailable: %s", exc)
        return None
    return RecordingManager(paths, catalog, queue_size=settings.recorder_queue)


def _make_jobs(services: Services) -> Any:
    """The job queue (training, evaluation...: each job its own process), started; or None,
    logged, if it fails: driving and recording must come up regardless."""
    try:
        from server.jobs import DEFAULT_KINDS, JobQueue

        jobs = JobQueue(services.catalog, services.paths, kinds={**DEFAULT_KINDS, "dataset_build": "server.datasets.worker"})
        jobs.start()
        return jobs
    except Exception:  # noqa: BLE001
        log.exception("job queue failed to start")
        return None


async def open_services(settings: Settings) -> Services:
    """Build and start everything; call on the event loop (from the app's lifespan)."""
    paths = settings.paths.ensure()
    catalog = Catalog(paths.catalog)
    recorder = _make_recorder(paths, catalog, settings)
    recovered: list[str] = []
    if recorder is not None:
        recovered = list(recorder.recover_unfinished())
        if recovered:
            log.warning("recovered %d unfinished recording(s): %s", len(recovered), recovered)
    topology = Topology()
    bridge = ZenohBridge(settings.zenoh, topology, recorder)
    control = ControlHub(bridge.send_command, settings.command_rate_hz, settings.operator_timeout_s)
    bridge.add_frame_listener(lambda rid, fs, _ns: control.on_applied(rid, fs.applied.seq, "frame"))
    bridge.add_state_listener(control.on_state)
    loop = asyncio.get_running_loop()
    try:
        bridge.start(loop)
    except Exception:
        if recorder is not None:
            recorder.close()
        catalog.close()
        raise
    control.start()
    services = Services(settings, paths, catalog, recorder, bridge, topology, control, DepthCache(), recovered=recovered)
    services.jobs = _make_jobs(services)
    log.info("server up: data in %s, zenoh %s", paths.root, settings.zenoh.listen or settings.zenoh.connect)
    return services


async def close_services(services: Services) -> None:
    """Stop robots, close recordings and jobs, then close Zenoh and the catalog."""
    try:
        await services.control.close()
    finally:
        try:
            if services.recorder is not None:
                await asyncio.to_thread(services.recorder.close)
        finally:
            if services.jobs is not None:
                try:
                    await asyncio.to_thread(services.jobs.stop)
                except Exception:  # noqa: BLE001
                    log.exception("closing the job queue failed")
            # Zenoh's close blocks while it flushes; keep it off the loop.
            await asyncio.to_thread(services.bridge.close)
            services.catalog.close()
