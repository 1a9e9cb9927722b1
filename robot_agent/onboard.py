"""Services that run on the robot beside the agent loop: the autopilot and the deploy endpoint.

Kept out of :mod:`robot_agent.agent` so that the loop never imports a model runtime; only a
robot started with ``--model`` or ``--model-store`` loads onnxruntime (or torch).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

log = logging.getLogger("steerlab.onboard")


def attach_autopilot(
    agent: Any,
    *,
    model: Path | None = None,
    store_dir: Path | None = None,
    backend: str = "auto",
    threads: int | None = None,
) -> Any:
    """Give a started agent its autopilot, and serve model pushes if a store is given.

    ``model`` (a model file or a run's ``export/`` folder) is loaded at once; otherwise the
    store's current model, if any. Returns the running ``DeployService`` (close it before
    stopping the agent), or None without a store.
    """
    from robot_agent.autopilot import activator, autopilot_from_path
    from robot_agent.model_receiver import DeployService
    from robot_agent.model_store import ModelStore

    activate = activator(agent, backend, threads)
    store = ModelStore(store_dir) if store_dir is not None else None
    if model is not None:
        agent.set_autopilot(autopilot_from_path(model, backend, threads))
    elif store is not None and (current := store.current()) is not None:
        try:
            activate(current)
            log.info("autopilot: loaded %s (%s) from the model store", current.name, current.sha256[:12])
        except Exception:  # noqa: BLE001 - a broken stored model must not keep the robot from starting
            log.exception("the store's current model %s failed to load; no autopilot", current.sha256[:12])
    if store is None:
        return None
    service = DeployService(agent.config.robot_id, agent.session, store, activate)
    service.start()
    return service
