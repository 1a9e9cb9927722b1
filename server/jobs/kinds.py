"""Every kind of job the queue runs, in one place.

A kind names the module its process runs (``python -m <module> <kind> --data-dir D --job-id N
--args JSON``, speaking :mod:`server.jobs.progress`) and, optionally, what to do when that
process dies without saying why (killed outright, out of memory): a ``"module:function"``
called in the queue's process with ``(catalog, job, returncode)`` (the job a
:class:`server.catalog.jobs.JobRow`). The names are strings, so
the queue stays generic and the web process imports no worker until a job of its kind fails.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class JobKind:
    """How to run one kind of job."""

    module: str
    """Run as ``python -m module``."""
    on_failure: str | None = None
    """``"module:function"``, called with (catalog, job, returncode) when the process fails."""
    lane: str = "compute"
    """Jobs of one lane run one after another (up to the queue's ``max_parallel``); lanes run side
    by side. Hours of training hold the ``compute`` lane, so a dataset build or export, which takes
    minutes, has its own ``data`` lane and does not wait behind it."""

    def failure_hook(self) -> Callable[..., Any] | None:
        """The imported ``on_failure`` function, or None."""
        if self.on_failure is None:
            return None
        module, attr = self.on_failure.split(":", 1)
        hook: Callable[..., Any] = getattr(importlib.import_module(module), attr)
        return hook


_LEARN = "server.learn.worker"

JOB_KINDS: dict[str, JobKind] = {
    "train": JobKind(_LEARN, on_failure=f"{_LEARN}:on_job_failed"),
    "eval": JobKind(_LEARN),
    "report": JobKind(_LEARN),
    "export": JobKind(_LEARN),
    "dataset_build": JobKind("server.datasets.worker", lane="data"),
    "dataset_export": JobKind("server.datasets.worker", lane="data"),
    "closedloop": JobKind("server.closedloop.worker"),
    "dagger": JobKind("server.dagger.worker"),
}
"""kind -> :class:`JobKind`: what the server's queue runs (train, eval, report and export are the
learn worker's, dataset builds and exports the datasets worker's, closed-loop evaluations the closed-loop one's, DAgger chains
the DAgger one's). Dataset builds and exports run in the ``data`` lane, beside the rest."""
