"""``steerlab demo``: the server and a simulated robot in one command.

The server listens for Zenoh on loopback and the agent (in this process, on its own thread)
connects to it, so no router is needed and nothing leaves the host. Ctrl-C or SIGTERM shuts
down in the order that keeps data and robot safe: the server stops the robot and closes its
recordings and Zenoh session, then the agent stops and closes its own.
"""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any

import click

from robot_agent.zenoh_config import DEFAULT_ENDPOINT
from server.cli.options import data_dir_option
from server.cli.serve import foxglove_option

log = logging.getLogger("steerlab.demo")


def start_sim_agent(endpoint: str, robot_id: str, world: str, seed: int, autodrive: bool = False,
                    rate_hz: float = 30.0) -> Any:
    """Build the MuJoCo world and start the real agent on it, connected to ``endpoint``."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.sim import build_sim
    from robot_agent.zenoh_config import connector

    from robot_agent.sim.expert import ExpertDriver
    from robot_agent.sources import ExpertSource

    camera, drive, sim_world = build_sim(world, seed, realtime=True, camera_hz=rate_hz)
    # The expert labels every frame (what it would do), and drives only with autodrive.
    expert = ExpertSource(ExpertDriver(sim_world, seed=seed))
    config = AgentConfig(robot_id=robot_id, rate_hz=rate_hz, cmd_timeout=0.3, autodrive=autodrive, realtime=True)
    agent = Agent(config, camera, drive, connector(endpoint), world=sim_world, source=expert if autodrive else None,
                  labeler=expert)
    agent.start()
    return agent


def attach_demo_autopilot(agent: Any, data_dir: Path) -> Any:
    """Let the demo robot take models pushed from the UI, if a model runtime is installed."""
    try:
        from robot_agent.onboard import attach_autopilot

        return attach_autopilot(agent, store_dir=data_dir / "robot-models")
    except ImportError as exc:
        log.warning("deploy disabled: %s (install steerlab[autopilot])", exc)
        return None


@click.command()
@click.option("--world", default="office", show_default=True, help="Sim world preset (empty_room, office, corridor, ...).")
@click.option("--seed", default=0, show_default=True, type=int, help="Sim world seed.")
@click.option("--robot-id", default="sim1", show_default=True)
@data_dir_option
@click.option("--host", default="127.0.0.1", show_default=True, help="HTTP host of the web UI.")
@click.option("--port", default=8000, show_default=True, type=int, help="HTTP port of the web UI.")
@click.option("--listen", "endpoint", default=DEFAULT_ENDPOINT, show_default=True,
              help="Zenoh endpoint the server listens on and the agent connects to.")
@click.option("--autodrive", is_flag=True, help="Let the sim's expert drive whenever no operator does.")
@click.option("--log-level", default="info", type=click.Choice(["debug", "info", "warning", "error"]))
@click.option("--no-auth", is_flag=True, help="No login (anyone who reaches the port can drive). Not for shared networks.")
@foxglove_option
def demo(world: str, seed: int, robot_id: str, data_dir: Path, host: str, port: int, endpoint: str,
         autodrive: bool, log_level: str, no_auth: bool, foxglove: int | None) -> None:
    """Start the server and a simulated robot; open the printed URL to drive it."""
    from robot_agent.sim import WORLD_PRESETS
    from robot_agent.zenoh_config import listener
    from server.cli.serve import NO_AUTH_WARNING, BackgroundServer, announce_foxglove, announce_login
    from server.settings import Settings

    if world not in WORLD_PRESETS:
        raise click.BadParameter(f"unknown world {world!r}; known: {', '.join(WORLD_PRESETS)}", param_hint="--world")
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    settings = Settings(data_dir=data_dir, host=host, port=port, zenoh=listener(endpoint), auth=not no_auth,
                        foxglove_port=foxglove)
    if no_auth:
        click.secho(NO_AUTH_WARNING, fg="red", bold=True, err=True)
    server = BackgroundServer(settings, log_level="warning")
    agent = deploy = None
    try:
        server.start()
        if not stop.is_set():
            agent = start_sim_agent(endpoint, robot_id, world, seed, autodrive)
            click.echo(f"steerlab demo: robot {robot_id!r} in the {world!r} world (seed {seed})")
            click.echo(f"  open {server.url}/#/drive?robot={robot_id}   (data in {data_dir}; Ctrl-C stops)")
            announce_foxglove(server.app, server.url, robot_id, click.echo)
            announce_login(server.app, server.url, click.echo)
            deploy = attach_demo_autopilot(agent, data_dir)
        while not stop.wait(0.5):
            if agent is not None and not agent.running:
                raise click.ClickException("the simulated agent died; see the log")
    finally:
        click.echo("stopping: robot, recordings, Zenoh…")
        server.stop(unfreeze=False)  # the process ends here
        if deploy is not None:
            deploy.close()
        if agent is not None:
            agent.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        click.echo("stopped cleanly")
