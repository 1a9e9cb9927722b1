"""``GET /api/system``: the graph of agents, server and key expressions, with traffic figures."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request

from server.routes import services_of
from server.link.topology import SERVER_NODE
from server.routes.models import Open

router = APIRouter(prefix="/api/system", tags=["system"])


class SystemGraph(Open):
    """The graph the System page draws (nodes and edges are free-form objects)."""

    nodes: list[dict[str, Any]]
    """The server, then one per agent: id, kind, label and its figures."""
    edges: list[dict[str, Any]]
    """One per key expression and source: rates, totals, drops, decode errors."""
    viewers: dict[str, int]
    """robot id -> live viewers."""
    operators: dict[str, str]
    """robot id -> who holds its lease."""
    unattributed_decode_errors: int
    stamp: float


@router.get("", response_model=SystemGraph)
def system(request: Request) -> dict[str, Any]:
    """Nodes (server, agents, browsers) and edges (one per key expression and direction).

    Edge figures: ``rate_hz`` and ``bandwidth_bps`` over the last 2 s, totals, ``drops``
    (frame sequence gaps) and ``decode_errors``.
    """
    s = services_of(request)
    now = time.time()
    nodes: list[dict[str, Any]] = [{
        "id": SERVER_NODE, "kind": "server", "label": "steerlab server",
        "zenoh": s.settings.zenoh.listen or s.settings.zenoh.connect,
        "decode_errors": s.bridge.decode_errors, "recording": s.recorder is not None,
    }]
    for r in s.bridge.list_robots():
        st = r.state
        nodes.append({
            "id": r.robot_id, "kind": "agent", "label": r.robot_id, "alive": r.alive,
            "last_seen_s": round(now - r.last_seen, 3),
            "fps": None if st is None else st.fps,
            "stop_reason": None if st is None else st.stop_reason,
            "frames_dropped": None if st is None else st.frames_dropped,
            "agent_decode_errors": None if st is None else st.decode_errors,
        })
    edges = s.topology.edges()
    viewers = {rid: n for rid, n in s.live_viewers.items() if n}
    operators = {rid: ch.holder.name for rid, ch in s.control.channels.items() if ch.holder is not None}
    return {"nodes": nodes, "edges": edges, "viewers": viewers, "operators": operators,
            "unattributed_decode_errors": s.topology.unattributed_errors, "stamp": now}


class StorageReport(Open):
    """``steerlab check``'s quick report (:class:`server.integrity.Report`): disk use and problems."""

    root: str
    disk_total: int
    disk_free: int
    usage: dict[str, dict[str, int]]
    """area (recordings, trash, datasets, runs, ...) -> ``bytes`` and ``files``."""
    checked: dict[str, int]
    problems: list[dict[str, str]]
    """Each with ``kind``, ``subject``, ``detail`` and ``fix`` (the command that deals with it)."""
    ok: bool


@router.get("/storage", response_model=StorageReport)
def storage(request: Request) -> dict[str, Any]:
    """The data directory's disk use per area, the free space, and the quick integrity check of
    every session, dataset and run (read only; ``steerlab check --deep`` reads every byte)."""
    from server.integrity import check_data_dir

    s = services_of(request)
    return check_data_dir(s.paths, s.catalog).to_dict()
