"""Container health check for a steerlab agent: is its liveliness token visible on the network?

Run as ``python docker/healthcheck_agent.py --robot-id ID --zenoh-config FILE``. It opens a
short Zenoh session with the agent's own config (same router, same credentials), asks for
``steerlab/<id>/alive`` and exits 0 if the agent answers, 1 otherwise. That checks what
matters end to end: the agent process runs, its Zenoh session is up and the router sees
it. Standard library + zenoh only, so it runs in the agent image as is.
"""

from __future__ import annotations

import argparse
import sys


def agent_alive(robot_id: str, config: object, timeout_s: float = 2.0) -> bool:
    """True if some session holds the liveliness token ``steerlab/<robot_id>/alive``."""
    import zenoh

    session = zenoh.open(config)
    try:
        replies = session.liveliness().get(f"steerlab/{robot_id}/alive", timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return True
        return False
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    import zenoh

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot-id", required=True)
    p.add_argument("--zenoh-config", required=True)
    p.add_argument("--timeout", type=float, default=2.0)
    a = p.parse_args(argv)
    try:
        ok = agent_alive(a.robot_id, zenoh.Config.from_file(a.zenoh_config), a.timeout)
    except Exception as exc:  # noqa: BLE001 - any failure is "unhealthy"
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    print("healthy" if ok else f"unhealthy: no liveliness token for {a.robot_id}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
