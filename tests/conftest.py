"""Shared test fixtures: a data directory, a free loopback Zenoh endpoint, a running server,
a simulated agent, and a headless Chromium driven through Playwright.

Everything runs on 127.0.0.1 with multicast scouting off. Fixtures close what they open.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Callable, Iterator, NoReturn

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


SLOW: set[str] = {
    # Whole files: training, job processes, torchrun, fault injection, fuzzing, recordings made twice.
    "test_api_fuzz.py", "test_autopilot.py", "test_collect_determinism.py", "test_ddp.py", "test_fault_netns.py",
    "test_faults.py", "test_jobs.py", "test_learn_e2e.py", "test_lerobot_export.py", "test_reproduction_recipe.py",
    "test_scoring.py", "test_shutdown.py",
    "test_deploy_figures.py",  # exports a model and drives it closed-loop once (tens of seconds on 2 busy cores)
    # Single tests (several seconds each on a quiet 2-core machine).
    "test_closedloop.py::test_straight_model_and_expert_on_two_episodes",
    "test_closedloop.py::test_eval_cli_closed_loop",
    "test_closedloop.py::test_an_episode_is_reproducible",
    "test_curate_api.py::test_import_and_dataset_build_job",
    "test_datasets.py::test_exports",
    "test_datasets.py::test_build_from_more_sessions_than_the_library_keeps_open",
    "test_datasets.py::test_layout_matches_the_contract",
}
"""Tests marked ``slow`` here, in one place (files may also mark themselves, as test_job_kinds.py
does); ``pytest -m "not slow and not browser"`` is the fast tier. A name that no longer exists is
an error, so a renamed test cannot drop out of the tier unnoticed."""


def pytest_configure(config: pytest.Config) -> None:
    here = Path(__file__).parent
    for entry in SLOW:
        file, _, name = entry.partition("::")
        path = here / file
        if not path.exists() or (name and f"def {name}(" not in path.read_text(encoding="utf-8")):
            raise pytest.UsageError(f"tests/conftest.py SLOW names {entry!r}, which does not exist")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        file = item.path.name
        if file in SLOW or f"{file}::{item.originalname if isinstance(item, pytest.Function) else item.name}" in SLOW:
            item.add_marker(pytest.mark.slow)


def skip_unless_ci(reason: str) -> NoReturn:
    """Skip for a part of the machine that is missing here (Chromium, root for namespaces or a
    tmpfs); under CI (``$CI`` set, as ``.ci/run`` does) fail instead, since CI provides all of it."""
    if os.environ.get("CI"):
        pytest.fail(f"CI must provide this: {reason}")
    pytest.skip(reason)


@pytest.fixture
def skip_or_fail() -> Callable[[str], NoReturn]:
    """:func:`skip_unless_ci` for tests and fixtures."""
    return skip_unless_ci


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    """An empty steerlab data directory."""
    d = tmp_path / "steerlab-data"
    d.mkdir()
    return d


@pytest.fixture
def zenoh_endpoint() -> str:
    """A loopback TCP endpoint free right now, for one listener and its connectors."""
    from robot_agent.zenoh_config import free_tcp_endpoint

    return free_tcp_endpoint()


@pytest.fixture
def server_settings(data_dir: Path, zenoh_endpoint: str) -> Any:
    """Server settings on a free HTTP port, listening for Zenoh on ``zenoh_endpoint``.

    Login is off here (the tests call the API directly); tests of access control set
    ``auth = True`` themselves (tests/test_auth.py)."""
    from robot_agent.zenoh_config import listener
    from server.cli.serve import free_port
    from server.settings import Settings

    return Settings(data_dir=data_dir, host="127.0.0.1", port=free_port(), zenoh=listener(zenoh_endpoint), auth=False)


@pytest.fixture
def live_server(server_settings: Any) -> Iterator[Any]:
    """The real app under uvicorn on a thread (``.url``, ``.app``, ``.services``)."""
    from server.cli.serve import BackgroundServer

    with BackgroundServer(server_settings) as srv:
        yield srv


@pytest.fixture
def start_agent(zenoh_endpoint: str) -> Iterator[Callable[..., Any]]:
    """Factory: ``start_agent(robot_id="sim1", world="empty_room", **config)`` starts the real
    agent on the simulator, connected to ``zenoh_endpoint``; all are stopped at teardown."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.zenoh_config import connector

    agents: list[Any] = []

    def start(robot_id: str = "sim1", world: str = "empty_room", seed: int = 0, **config: Any) -> Any:
        cam, drive, w = build_test_sim(world, seed)
        cfg = dict(rate_hz=30, cmd_timeout=0.3, autodrive=False, realtime=True)
        cfg.update(config)
        agent = Agent(AgentConfig(robot_id=robot_id, **cfg), camera=cam, drive=drive, zenoh=connector(zenoh_endpoint), world=w)
        agent.start()
        agents.append(agent)
        return agent

    yield start
    for a in agents:
        a.stop()


@pytest.fixture
def sim_server(live_server: Any, start_agent: Callable[..., Any]) -> Any:
    """The live server with a sim agent ``sim1`` connected and its first State received."""
    start_agent("sim1")
    bridge = live_server.services.bridge
    assert bridge.wait_for(lambda: (r := bridge.robot("sim1", create=False)) is not None and r.state is not None, 15)
    return live_server


def build_test_sim(world: str, seed: int) -> tuple[Any, Any, Any]:
    """The MuJoCo sim (``robot_agent.sim.build_sim``), as the agent runs it."""
    from robot_agent.sim import build_sim

    cam, drive, w = build_sim(world, seed=seed)
    return cam, drive, w


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    """A headless Debian Chromium (Playwright ``Browser``); tests open their own pages.

    Module-scoped: Playwright's sync API keeps an event loop running on the main thread
    while it is open, which would break ``asyncio.run`` in later, unrelated test modules.
    """
    if not Path(CHROMIUM).exists() or shutil.which(CHROMIUM) is None:
        skip_unless_ci(f"{CHROMIUM} not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[tuple[Any, Any]]:
    """A fresh data directory and its real SQLite catalog (closed afterwards)."""
    from server.catalog import Catalog
    from server.settings import DataDir

    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    yield paths, cat
    cat.close()


def signed_in_server(settings: Any) -> Any:
    """The real app with login on, as a context manager whose server carries ``link`` (the
    one-time sign-in link) and ``token`` (the operator token) that start-up announced."""
    from contextlib import contextmanager

    from server.cli.serve import BackgroundServer, announce_login

    @contextmanager
    def run() -> Iterator[Any]:
        settings.auth = True
        with BackgroundServer(settings) as srv:
            lines: list[str] = []
            announce_login(srv.app, srv.url, lines.append)
            srv.link = lines[0].split(": ", 1)[1]
            srv.token = lines[1].rsplit(" ", 1)[1]
            yield srv

    return run()

