#!/usr/bin/env python3
"""Per-robot Zenoh credentials and access control for a steerlab fleet (stdlib only).

Each robot ``<id>`` gets its own user ``robot-<id>`` with a random password, and ACL rules that
scope it to its own keys under ``steerlab/<id>/``: it may publish ``frames``, ``state`` and its
``alive`` token, and subscribe to (and receive) its own ``cmd`` only. One compromised robot
can therefore neither speak for another robot nor hear another robot's commands.

``router.json5`` in ``docker/zenoh/`` is the template: its rule, subject and policy lists end
with ``/* @robot-rules@ */``, ``/* @robot-subjects@ */`` and ``/* @robot-policies@ */``, which
this script fills in. Usage (``docker/make-certs.sh`` runs it)::

    python3 docker/fleet_acl.py OUT_DIR ROBOT_ID [ROBOT_ID ...]

writes ``OUT_DIR/router.json5``, adds missing users to ``OUT_DIR/credentials.txt`` (existing
passwords are kept) and writes ``OUT_DIR/agent-<id>.json5`` for each robot.
"""

from __future__ import annotations

import json
import re
import secrets
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # as robot_agent.protocol.validate_robot_id
MARKERS = {"rules": "/* @robot-rules@ */", "subjects": "/* @robot-subjects@ */", "policies": "/* @robot-policies@ */"}


def robot_user(robot_id: str) -> str:
    return f"robot-{robot_id}"


def robot_acl(robot_id: str) -> dict[str, list[dict[str, object]]]:
    """The rules, subject and policy of one robot: its own keys and nothing else."""
    if not ROBOT_ID.match(robot_id):
        raise ValueError(f"bad robot id {robot_id!r}")
    base = f"steerlab/{robot_id}"
    data = [f"{base}/frames", f"{base}/state", f"{base}/alive"]
    rules = [
        {"id": f"{robot_id}-sends-data", "permission": "allow", "flows": ["ingress"],
         "messages": ["put", "liveliness_token"], "key_exprs": data},
        {"id": f"{robot_id}-subscribes-commands", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": [f"{base}/cmd"]},
        {"id": f"{robot_id}-receives-commands", "permission": "allow", "flows": ["egress"],
         "messages": ["put"], "key_exprs": [f"{base}/cmd"]},
        {"id": f"{robot_id}-health-check", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["liveliness_query", "liveliness_token", "reply"], "key_exprs": [f"{base}/alive"]},
    ]
    subject = {"id": f"robot-{robot_id}", "usernames": [robot_user(robot_id)]}
    policy = {"id": f"robot-{robot_id}-policy", "subjects": [subject["id"]],
              "rules": [r["id"] for r in rules] + ["subscriptions-visible"]}
    return {"rules": rules, "subjects": [subject], "policies": [policy]}


def render_router(template: str, robot_ids: list[str]) -> str:
    """``template`` (docker/zenoh/router.json5) with every robot's ACL entries filled in."""
    parts: dict[str, list[dict[str, object]]] = {"rules": [], "subjects": [], "policies": []}
    for rid in robot_ids:
        for key, items in robot_acl(rid).items():
            parts[key] += items
    out = template
    for key, marker in MARKERS.items():
        if marker not in out:
            raise ValueError(f"the router template lacks {marker}")
        out = out.replace(marker, "".join(json.dumps(item) + ", " for item in parts[key]))
    return out


def read_credentials(path: Path) -> dict[str, str]:
    if not path.exists():
        return {}
    pairs = (line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    return {user: pw for user, pw in pairs}


def agent_config(template: str, robot_id: str, password: str) -> str:
    """``docker/zenoh/agent.json5`` with this robot's user and password."""
    return template.replace("robot-ROBOT_ID", robot_user(robot_id)).replace("CHANGE-ME-agent", password)


def write_fleet(out: Path, robot_ids: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    creds_path = out / "credentials.txt"
    creds = read_credentials(creds_path)
    creds.setdefault("steerlab-server", secrets.token_hex(16))
    for rid in robot_ids:
        creds.setdefault(robot_user(rid), secrets.token_hex(16))
    creds_path.write_text("".join(f"{u}:{p}\n" for u, p in creds.items()))
    (out / "router.json5").write_text(render_router((HERE / "zenoh" / "router.json5").read_text(), robot_ids))
    agent_template = (HERE / "zenoh" / "agent.json5").read_text()
    for rid in robot_ids:
        (out / f"agent-{rid}.json5").write_text(agent_config(agent_template, rid, creds[robot_user(rid)]))
    server = (HERE / "zenoh" / "server.json5").read_text().replace("CHANGE-ME-server", creds["steerlab-server"])
    (out / "server.json5").write_text(server)


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    write_fleet(Path(argv[0]), argv[1:])
    print(f"wrote ACL and credentials for robots {', '.join(argv[1:])} in {argv[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
