"""``steerlab agent``: run the robot agent on a robot, or on the MuJoCo simulator."""

from __future__ import annotations

import logging
import signal
import threading
from pathlib import Path
from typing import Any

import click

from robot_agent.sim.views import VIEW_HELP, VIEWS
from robot_agent.zenoh_config import DEFAULT_ENDPOINT, ZenohSettings


def _options(pairs: tuple[str, ...]) -> dict[str, Any]:
    """Parse ``key=value`` backend options; values are read as JSON where they parse."""
    import json

    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"expected key=value, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def zenoh_from_cli(connect: tuple[str, ...], listen: tuple[str, ...], config: Path | None) -> ZenohSettings:
    """Zenoh settings from the shared ``--connect/--listen/--zenoh-config`` flags.

    With none given, the agent connects to a server on loopback: nothing leaves this host.
    """
    if not connect and not listen and config is None:
        connect = (DEFAULT_ENDPOINT,)
    return ZenohSettings(listen=list(listen), connect=list(connect), config_file=config)


@click.command()
@click.option("--robot-id", default="robot1", show_default=True, help="Robot id: the key chunk steerlab/<id>/...")
@click.option("--sim/--no-sim", default=False, help="Use the MuJoCo simulator as camera and drive.")
@click.option("--world", default="office", show_default=True, help="Sim world preset.")
@click.option("--seed", default=0, show_default=True, type=int, help="Sim world seed.")
@click.option("--camera", "camera_type", default=None, help="Camera backend type (realsense, ros2, ...).")
@click.option("--drive", "drive_type", default=None, help="Drive backend type (serial, ros2, ...).")
@click.option("--camera-opt", multiple=True, help="Camera backend option key=value (repeatable).")
@click.option("--drive-opt", multiple=True, help="Drive backend option key=value (repeatable).")
@click.option("--rate", default=30.0, show_default=True, type=click.FloatRange(1, 90), help="Loop rate in Hz.")
@click.option("--loop-priority", default=0, show_default=True, type=click.IntRange(0, 99),
              help="SCHED_FIFO priority for the camera loop thread (1-99; 0 = normal): ticks stay on time beside "
                   "other work. Needs CAP_SYS_NICE or an rtprio limit.")
@click.option("--cmd-timeout", default=0.3, show_default=True, type=click.FloatRange(0.05, 5), help="Stop after this long without a valid command (s).")
@click.option("--jpeg-quality", default=90, show_default=True, type=click.IntRange(1, 100))
@click.option("--autodrive", is_flag=True, help="Sim only: the privileged-geometry expert drives (unattended collection).")
@click.option("--reaction-delay", default=0.25, show_default=True, type=float, help="Expert reaction delay (s).")
@click.option("--expert-noise", default=0.1, show_default=True, type=float, help="Expert steering noise (0..1).")
@click.option("--expert-view", type=click.Choice(VIEWS), default="full", show_default=True,
              help=f"Sim only: what the expert perceives: {VIEW_HELP}.")
@click.option("--speed", default=1.0, show_default=True, type=float, help="Sim pacing: multiple of real time; 0 = as fast as possible.")
@click.option("--model", type=click.Path(exists=True, path_type=Path), help="Exported model (file or a run's export/ folder) for autopilot mode.")
@click.option("--model-store", type=click.Path(file_okay=False, path_type=Path), help="Folder of pushed models; enables deploy from the server.")
@click.option("--model-backend", type=click.Choice(["auto", "onnx", "openvino", "torchscript"]), default="auto", show_default=True,
              help="auto: ONNX Runtime (or TorchScript), unless a pushed model's card names OpenVINO; openvino: model.onnx in bf16.")
@click.option("--autopilot-threads", type=click.IntRange(1, 64), default=None, help="Inference threads (1 suits a 2-core robot).")
@click.option("--autopilot-quantize/--autopilot-clamp", default=True, show_default=True, help="Quantize model output to the steering levels, or only clamp it.")
@click.option("--connect", multiple=True, help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447).")
@click.option("--listen", multiple=True, help="Zenoh endpoint to listen on.")
@click.option("--zenoh-config", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="A Zenoh JSON5 config file.")
@click.option("--log-level", default="INFO", show_default=True)
def agent(**o: Any) -> None:
    """Run the robot agent: stream RGB-D framesets and obey (safe) commands over Zenoh."""
    logging.basicConfig(level=o["log_level"].upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.hardware.base import Camera, Drive, UnknownBackend, make_camera, make_drive

    camera: Camera
    drive: Drive
    world = source = labeler = None
    if o["sim"]:
        from robot_agent.sim import build_sim
        from robot_agent.sim.expert import ExpertDriver
        from robot_agent.sources import ExpertSource

        realtime = o["speed"] == 1.0
        camera, drive, world = build_sim(o["world"], o["seed"], realtime=realtime, camera_hz=o["rate"])
        # The expert labels every frame in the sim (what it would do), and drives with --autodrive.
        labeler = ExpertSource(
            ExpertDriver(world, reaction_delay_s=o["reaction_delay"], noise=o["expert_noise"], seed=o["seed"],
                         view=o["expert_view"])
        )
        if o["autodrive"]:
            source = labeler
    else:
        if o["autodrive"]:
            raise click.UsageError("--autodrive needs --sim: the expert uses the simulator's geometry")
        if not o["camera_type"] or not o["drive_type"]:
            raise click.UsageError("give --sim, or both --camera TYPE and --drive TYPE")
        try:
            camera = make_camera(o["camera_type"], **_options(o["camera_opt"]))
            drive = make_drive(o["drive_type"], **_options(o["drive_opt"]))
        except UnknownBackend as exc:
            raise click.UsageError(str(exc)) from None
        except ImportError as exc:
            raise click.ClickException(f"backend needs a package that is not installed: {exc}") from None
    config = AgentConfig(
        robot_id=o["robot_id"],
        rate_hz=o["rate"],
        cmd_timeout=o["cmd_timeout"],
        jpeg_quality=o["jpeg_quality"],
        realtime=o["speed"] == 1.0,
        speed=o["speed"],
        autodrive=o["autodrive"],
        autopilot_quantize=o["autopilot_quantize"],
        loop_priority=o["loop_priority"],
    )
    try:
        config.validate()
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    zs = zenoh_from_cli(o["connect"], o["listen"], o["zenoh_config"])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    click.echo(f"steerlab agent {config.robot_id}: {'sim ' + o['world'] if o['sim'] else o['camera_type']} "
               f"at {config.rate_hz:g} Hz; zenoh connect={zs.connect} listen={zs.listen}")
    robot = Agent(config, camera, drive, zs, world=world, source=source, labeler=labeler)
    robot.start()
    deploy = None
    try:
        if o["model"] is not None or o["model_store"] is not None:
            from robot_agent.onboard import attach_autopilot

            deploy = attach_autopilot(robot, model=o["model"], store_dir=o["model_store"],
                                      backend=o["model_backend"], threads=o["autopilot_threads"])
        while not stop.wait(0.5):
            if not robot.running:
                raise click.ClickException("agent loop died; see the log")
    finally:
        if deploy is not None:
            deploy.close()
        robot.stop()
    click.echo("agent stopped")
