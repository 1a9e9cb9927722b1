"""The ``steerlab`` command line.

Each subcommand lives in the module of its area and is imported only when it is run, so that
``steerlab agent`` on a robot never imports FastAPI, and nothing imports torch unless it needs a
net (train, eval, export, closed loop).
The command names are stable and documented in the README.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

import click

# name -> "module:attribute". Keep names stable: they are the product's interface.
COMMANDS: dict[str, str] = {
    "demo": "server.cli.demo:demo",
    "serve": "server.cli.serve:serve",
    "agent": "robot_agent.cli:agent",
    "sessions": "server.cli.sessions:sessions",
    "dataset": "server.cli.dataset:dataset",
    "train": "server.cli.learn:train",
    "eval": "server.cli.learn:eval_",
    "closedloop": "server.cli.closedloop:closedloop",
    "report": "server.cli.learn:report",
    "export": "server.cli.learn:export",
    "dagger": "server.cli.dagger:dagger",
    "jobs": "server.cli.jobs:jobs",
    "check": "server.cli.check:check",
}


class LazyGroup(click.Group):
    """A click group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name in COMMANDS if self._importable(name)]

    def _importable(self, name: str) -> bool:
        module = COMMANDS[name].split(":", 1)[0]
        try:
            return importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            return False

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        target = COMMANDS.get(cmd_name)
        if target is None:
            return None
        module_name, attr = target.split(":", 1)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                return None
            raise click.ClickException(
                f"'steerlab {cmd_name}' needs the package {exc.name!r}; install the matching extra, "
                f"e.g. pip install 'steerlab[all]'"
            ) from None
        command: click.Command = getattr(module, attr)
        return command


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="steerlab", message="steerlab %(version)s")
def main() -> None:
    """steerlab: collect, curate, learn and deploy end-to-end obstacle avoidance.

    Start with `steerlab demo`: a server and a simulated robot, with the UI on localhost.
    """


def run(*args: Any) -> None:
    """Entry point for ``python -m server.cli``."""
    main(*args)


if __name__ == "__main__":
    main()
