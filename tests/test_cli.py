"""The ``steerlab`` command tree: every command loads, and all of them share one ``--data-dir``."""

from __future__ import annotations

from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from server.cli import COMMANDS, main
from server.settings import DEFAULT_DATA_DIR, Settings


def _commands() -> dict[str, click.Command]:
    ctx = click.Context(main)
    out = {}
    for name in COMMANDS:
        cmd = main.get_command(ctx, name)
        assert cmd is not None, name
        out[name] = cmd
    return out


def _walk(cmd: click.Command, path: str) -> list[tuple[str, click.Command]]:
    if isinstance(cmd, click.Group):
        return [x for name, sub in cmd.commands.items() for x in _walk(sub, f"{path} {name}")]
    return [(path, cmd)]


def test_every_data_dir_option_is_the_shared_one() -> None:
    """One option, one help text, one default (resolved from the environment at run time)."""
    seen = []
    for name, top in _commands().items():
        for path, cmd in _walk(top, name):
            for p in cmd.params:
                if p.name == "data_dir":
                    seen.append(path)
                    assert p.default is None and p.callback is not None, path
                    assert "$STEERLAB_DATA_DIR" in (getattr(p, "help", "") or ""), path
    for expected in ("demo", "serve", "train", "eval", "closedloop", "report", "export", "sessions list", "dataset build"):
        assert expected in seen


def test_data_dir_env_and_default(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STEERLAB_DATA_DIR", raising=False)
    assert Settings().data_dir == DEFAULT_DATA_DIR
    monkeypatch.setenv("STEERLAB_DATA_DIR", str(tmp_path / "env"))
    assert Settings().data_dir == tmp_path / "env"
    res = CliRunner().invoke(main, ["dataset", "list"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "env" / "catalog.db").exists()
    res = CliRunner().invoke(main, ["dataset", "list", "--data-dir", str(tmp_path / "flag")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "flag" / "catalog.db").exists()


def test_closedloop_command_reports_a_missing_export(tmp_path: Path) -> None:
    res = CliRunner().invoke(main, ["closedloop", "nope", "--data-dir", str(tmp_path), "--episodes", "1"])
    assert res.exit_code == 1
    assert "no run 'nope'" in res.output
    (tmp_path / "runs" / "trained").mkdir(parents=True)
    res = CliRunner().invoke(main, ["closedloop", "trained", "--data-dir", str(tmp_path), "--episodes", "1"])
    assert res.exit_code == 1
    assert "run 'trained' has no export/; export the model first: steerlab export trained" in res.output
