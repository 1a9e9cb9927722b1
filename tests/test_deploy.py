"""Deploy: a model pushed over loopback Zenoh is verified, installed and activated; corruption is refused."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Iterator

import pytest

from robot_agent.model_receiver import DeployService
from robot_agent.model_wire import Begin, Chunk, Code, Commit, Reply, StatusQuery, decode_request, sha256_bytes
from robot_agent.model_store import ModelStore
from robot_agent.protocol import BadMagic, MalformedField, ProtocolError, TruncatedMessage, UnsupportedVersion
from robot_agent.zenoh_config import connector, listener
from server.link.model_push import DeployManager, DeployRejected, agent_models, push_model, request

CHUNK = 16 * 1024


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from server.synthetic.run import make_run

    d = tmp_path_factory.mktemp("runs") / "run-tiny"
    make_run(d, "netgated", "tiny", omega=0.1)
    return d


class Link:
    """A server-side session and an agent-side DeployService on loopback Zenoh."""

    def __init__(self, endpoint: str, store: Path) -> None:
        import threading

        self.server = listener(endpoint).open()
        self.agent_session = connector(endpoint).open()
        self.store = ModelStore(store)
        self.activated: list[Any] = []
        self.backends: list[str] = []
        self.fail_activation = False
        self.service = DeployService("sim1", self.agent_session, self.store, self._activate)
        self.service.start()
        # Declared after the queryable on the same link: once the server sees the token, it
        # can reach the queryable too.
        self.joined = threading.Event()
        self._watch = self.server.liveliness().declare_subscriber("steerlab/*/alive", lambda _s: self.joined.set(),
                                                                  history=True)
        self._token = self.agent_session.liveliness().declare_token("steerlab/sim1/alive")

    def _activate(self, model: Any) -> None:
        if self.fail_activation:
            raise RuntimeError("model does not load")
        from robot_agent.autopilot import load_model

        predictor = load_model(model.path, card=model.card)  # a real load: a broken file raises here
        self.activated.append(model)
        self.backends.append(predictor.backend)

    def close(self) -> None:
        self.service.close()
        self._token.undeclare()
        self._watch.undeclare()
        self.agent_session.close()
        self.server.close()


@pytest.fixture
def link(zenoh_endpoint: str, tmp_path: Path) -> Iterator[Link]:
    ln = Link(zenoh_endpoint, tmp_path / "store")
    assert ln.joined.wait(10), "agent session did not connect"
    yield ln
    ln.close()


def sha_hex(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_push_installs_verifies_and_activates(link: Link, run_dir: Path) -> None:
    model = run_dir / "export" / "model.onnx"
    seen: list[tuple[int, int]] = []
    body = push_model(link.server, "sim1", model, name="netgated:run-tiny", card={"run": "run-tiny"},
                      chunk_size=CHUNK, progress=lambda s, n: seen.append((s, n)))
    size = model.stat().st_size
    assert len(seen) == -(-size // CHUNK) > 3 and seen[-1] == (size, size)
    assert [s for s, _ in seen] == sorted(s for s, _ in seen)
    assert body["active"] and body["model"]["sha256"] == sha_hex(model)
    installed = Path(body["model"]["path"])
    assert installed.read_bytes() == model.read_bytes()
    assert [m.sha256 for m in link.activated] == [sha_hex(model)]
    status = agent_models(link.server, "sim1")
    assert status["current"]["sha256"] == sha_hex(model) and status["current"]["run"] == "run-tiny"
    assert status["transfer"] is None and not list(link.store.tmp.iterdir())
    # The same file again: the agent already has it, so nothing is re-sent.
    again = push_model(link.server, "sim1", model, name="x", chunk_size=CHUNK)
    assert again["model"]["sha256"] == sha_hex(model)
    assert link.service.counters["installed"] == 1


def test_corrupted_chunk_is_refused_and_resent(link: Link, run_dir: Path) -> None:
    model = run_dir / "export" / "model.onnx"

    class Flaky:
        """Flips one byte of the third chunk's data once, like a bad link would."""

        def __init__(self, session: Any) -> None:
            self.session, self.flipped = session, False

        def get(self, key: str, payload: bytes, timeout: float) -> Any:
            msg = decode_request(payload)
            if isinstance(msg, Chunk) and msg.index == 2 and not self.flipped:
                self.flipped = True
                payload = payload[:-1] + bytes([payload[-1] ^ 0xFF])
            return self.session.get(key, payload=payload, timeout=timeout)

    flaky = Flaky(link.server)
    push_model(flaky, "sim1", model, name="m", chunk_size=CHUNK)
    assert flaky.flipped and link.service.counters["chunk_checksum"] == 1
    assert link.store.current().sha256 == sha_hex(model)


def test_wrong_checksum_is_rejected_and_the_old_model_kept(link: Link, run_dir: Path, tmp_path: Path) -> None:
    good = run_dir / "export" / "model.onnx"
    push_model(link.server, "sim1", good, name="good", chunk_size=CHUNK)
    data = good.read_bytes()
    bad = bytes([data[0] ^ 1]) + data[1:]
    announced = sha256_bytes(data[::-1])  # what arrives differs from what BEGIN announced
    tid = os.urandom(16)
    total = -(-len(bad) // CHUNK)
    assert request(link.server, "sim1", Begin(tid, len(bad), CHUNK, total, announced, "bad", "model.onnx").encode(), 5).ok
    for i in range(total):
        part = bad[i * CHUNK:(i + 1) * CHUNK]
        assert request(link.server, "sim1", Chunk(tid, i, total, sha256_bytes(part), part).encode(), 5).ok
    reply = request(link.server, "sim1", Commit(tid, True).encode(), 30)
    assert reply.code == Code.CHECKSUM_MISMATCH and reply.body["got"] == hashlib.sha256(bad).hexdigest()
    assert link.store.current().name == "good" and len(link.activated) == 1
    assert len(link.store.list()) == 1 and not list(link.store.tmp.iterdir())


def test_a_model_that_does_not_load_is_not_activated(link: Link, tmp_path: Path, run_dir: Path) -> None:
    push_model(link.server, "sim1", run_dir / "export" / "model.onnx", name="good", chunk_size=CHUNK)
    broken = tmp_path / "model.onnx"
    broken.write_bytes(b"not an onnx model" * 100)
    with pytest.raises(DeployRejected) as err:
        push_model(link.server, "sim1", broken, name="broken", chunk_size=CHUNK)
    assert err.value.code == Code.LOAD_FAILED
    assert link.store.current().name == "good" and [m.name for m in link.activated] == ["good"]


def test_incomplete_and_unknown_transfers(link: Link) -> None:
    tid = os.urandom(16)
    data = b"x" * (3 * 1000)
    assert request(link.server, "sim1", Begin(tid, len(data), 1000, 3, sha256_bytes(data), "m", "model.ts").encode(), 5).ok
    r = request(link.server, "sim1", Commit(tid).encode(), 5)
    assert r.code == Code.INCOMPLETE and r.body["missing"] == [0, 1, 2]
    r = request(link.server, "sim1", Chunk(tid, 5, 3, sha256_bytes(b"x"), b"x").encode(), 5)
    assert r.code == Code.OUT_OF_RANGE
    r = request(link.server, "sim1", Chunk(os.urandom(16), 0, 3, sha256_bytes(b"x"), b"x").encode(), 5)
    assert r.code == Code.UNKNOWN_TRANSFER
    other = Begin(os.urandom(16), 10, 10, 1, sha256_bytes(b"0" * 10), "n", "model.ts")
    assert request(link.server, "sim1", other.encode(), 5).code == Code.BUSY
    r = request(link.server, "sim1", b"garbage!", 5)
    assert r.code == Code.BAD_REQUEST and link.service.counters["decode_errors"] == 1


def test_decoders_raise_typed_errors() -> None:
    tid = os.urandom(16)
    begin = Begin(tid, 2500, 1000, 3, b"\0" * 32, "név", "model.onnx", {"run": "r"})
    assert decode_request(begin.encode()) == begin
    assert decode_request(StatusQuery().encode()) == StatusQuery()
    raw = begin.encode()
    with pytest.raises(TruncatedMessage):
        decode_request(raw[:-3])
    with pytest.raises(BadMagic):
        decode_request(b"XYZ" + raw[3:])
    with pytest.raises(UnsupportedVersion):
        decode_request(raw[:3] + bytes([9]) + raw[4:])
    with pytest.raises(MalformedField):
        decode_request(Begin(tid, 2500, 1000, 2, b"\0" * 32, "n", "model.onnx").encode())  # total != ceil(size/chunk)
    with pytest.raises(MalformedField):
        decode_request(Begin(tid, 10, 10, 1, b"\0" * 32, "n", "../../etc/passwd").encode())
    for cut in range(len(raw)):
        with pytest.raises(ProtocolError):
            decode_request(raw[:cut])
    r = Reply(Code.CHUNK_CHECKSUM, {"index": 3})
    assert Reply.decode(r.encode()) == r


def test_manager_pushes_a_run_with_progress(link: Link, run_dir: Path) -> None:
    mgr = DeployManager(lambda: link.server, run_dir.parent, chunk_size=CHUNK)
    push = mgr.start("sim1", run_dir.name)
    with pytest.raises(FileNotFoundError):
        mgr.start("sim1", "../etc")
    import time

    deadline = time.monotonic() + 30
    while push.state == "running" and time.monotonic() < deadline:
        link.service._thread.join(0.02)  # a short wait on something real, not a bare sleep
    assert push.state == "done", push.error
    d = mgr.list("sim1")[0]
    assert d["fraction"] == 1.0 and d["result"]["model"]["run"] == run_dir.name
    assert link.store.current().name == f"netgated:{run_dir.name}"

def _measured_copy(run_dir: Path, run: Path, variant: str, **measured: float) -> Path:
    """A copy of the fixture's run whose card carries ``variant`` as measured and deployable (as an
    export on a dataset writes it)."""
    import json
    import shutil

    shutil.copytree(run_dir, run)
    card_file = run / "export" / "model_card.json"
    card = json.loads(card_file.read_text())
    card["variants"][variant].update(deployable=True, **measured)
    card_file.write_text(json.dumps(card))
    return run



def test_int8_variant_is_pushed_only_when_its_measured_accuracy_allows(link: Link, run_dir: Path, tmp_path: Path) -> None:
    import time

    from server.link.model_push import NotDeployable, export_of

    # The fixture's run has no dataset, so export could not measure the int8 variant: refused.
    with pytest.raises(NotDeployable, match="not measured"):
        export_of(run_dir, "onnx-int8fc")
    with pytest.raises(ValueError, match="backend"):
        export_of(run_dir, "int4")
    # A copy whose card carries a measured delta within 1 % (as an export on a dataset writes it).
    run = _measured_copy(run_dir, tmp_path / "runs" / "run-int8", "int8-fc", test_mae=0.101, mae_delta_pct=0.4)
    file, slim = export_of(run, "onnx-int8fc")
    assert file.name == "model_int8fc.onnx" and slim["precision"] == "int8-fc" and slim["variant"]["mae_delta_pct"] == 0.4
    mgr = DeployManager(lambda: link.server, run.parent, chunk_size=CHUNK)
    push = mgr.start("sim1", run.name, "onnx-int8fc")
    deadline = time.monotonic() + 30
    while push.state == "running" and time.monotonic() < deadline:
        link.service._thread.join(0.02)
    assert push.state == "done", push.error
    current = link.store.current()
    assert current.name == "netgated:run-int8:int8-fc" and current.card["precision"] == "int8-fc"
    assert current.sha256 == sha_hex(file) and link.activated[-1].sha256 == current.sha256  # loaded for real


def test_openvino_variant_reaches_the_agent_as_the_same_file_with_its_card(link: Link, run_dir: Path, tmp_path: Path) -> None:
    """openvino-bf16 is model.onnx again: the agent already has the file, so only the card changes, and it runs on OpenVINO."""
    import json
    import time

    from server.link.model_push import NotDeployable, export_of

    with pytest.raises(NotDeployable, match="not measured"):  # the fixture's card could not measure it
        export_of(run_dir, "openvino-bf16")
    run = _measured_copy(run_dir, tmp_path / "runs" / "run-ov", "openvino-bf16", test_mae=0.1003, mae_delta_pct=0.3)
    file, slim = export_of(run, "openvino-bf16")
    assert file.name == "model.onnx" and slim["precision"] == "openvino-bf16"
    assert slim["variant"]["runtime"] == "openvino" and slim["variant"]["precision_hint"] == "bf16"
    assert slim["variant"]["mae_delta_pct"] == 0.3 and "bf16" in slim["variant"]["precision"]
    mgr = DeployManager(lambda: link.server, run.parent, chunk_size=CHUNK)

    def push(backend: str) -> Any:
        p = mgr.start("sim1", run.name, backend)
        deadline = time.monotonic() + 30
        while p.state == "running" and time.monotonic() < deadline:
            link.service._thread.join(0.02)
        assert p.state == "done", p.error
        return p

    push("onnx")
    assert link.store.current().card["precision"] == "fp32" and link.backends == ["onnx"]
    push("openvino-bf16")
    current = link.store.current()
    assert current.name == "netgated:run-ov:openvino-bf16" and current.card["variant"]["runtime"] == "openvino"
    assert current.sha256 == sha_hex(file) and [m.sha256 for m in link.store.list()] == [current.sha256]
    assert link.backends == ["onnx", "openvino"] and link.service.counters["installed"] == 1  # not sent twice
    assert json.loads((Path(current.path).parent / "model_card.json").read_text())["precision"] == "openvino-bf16"


@pytest.mark.browser
def test_routes_and_pages_push_a_run_to_a_live_agent_and_show_the_driving_model(
        server_settings: Any, zenoh_endpoint: str, start_agent: Any, run_dir: Path,
        tmp_path: Path, chromium: Any) -> None:
    import shutil
    import time

    import httpx

    from robot_agent.autopilot import activator
    from server.cli.serve import BackgroundServer

    runs = Path(server_settings.data_dir) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    shutil.copytree(run_dir, runs / "run-tiny")
    sha = sha_hex(run_dir / "export" / "model.onnx")
    with BackgroundServer(server_settings) as srv:
        agent = start_agent("sim1")
        service = DeployService("sim1", connector(zenoh_endpoint), ModelStore(tmp_path / "robot-store"), activator(agent))
        service.start()
        try:
            bridge = srv.services.bridge
            assert bridge.wait_for(lambda: bool((r := bridge.robot("sim1", create=False)) and r.alive and r.state), 15)
            with httpx.Client(base_url=srv.url, timeout=15) as http:
                listed = http.get("/api/deploy/runs").json()
                assert [r["run_id"] for r in listed] == ["run-tiny"] and listed[0]["arch"] == "netgated"
                deadline = time.monotonic() + 15
                while http.get("/api/deploy/robots/sim1").json()["store"] is None:  # agent's queryable reachable
                    assert time.monotonic() < deadline
                assert http.post("/api/deploy/robots/sim1/push", json={"run_id": "nope"}).status_code == 404
                refused = http.post("/api/deploy/robots/sim1/push", json={"run_id": "run-tiny", "backend": "onnx-int8fc"})
                assert refused.status_code == 409 and "not deployable" in refused.json()["detail"]
                assert listed[0]["variants"]["int8-fc"]["deployable"] is False
                assert listed[0]["variants"]["openvino-bf16"]["runtime"] == "openvino"
                refused = http.post("/api/deploy/robots/sim1/push", json={"run_id": "run-tiny", "backend": "openvino-bf16"})
                assert refused.status_code == 409 and "not deployable" in refused.json()["detail"]
                p = http.post("/api/deploy/robots/sim1/push", json={"run_id": "run-tiny"})
                assert p.status_code == 202, p.text
                while (d := http.get("/api/deploy/pushes", params={"robot_id": "sim1"}).json()[0])["state"] == "running":
                    assert time.monotonic() < deadline + 30
                assert d["state"] == "done" and d["fraction"] == 1.0, d
                # The agent now drives with it: its state names the model and the Drive page can show it.
                assert bridge.wait_for(lambda: ((bridge.robot("sim1").state.extra or {}).get("autopilot") or {})
                                       .get("sha256") == sha, 10)
                info = http.get("/api/deploy/robots/sim1").json()
                assert info["autopilot"]["run"] == "run-tiny" and info["store"]["current"]["sha256"] == sha
                r = http.post("/api/deploy/robots/sim1/mode", json={"mode": "autopilot"})
                assert r.status_code == 409  # nobody holds the lease: no heartbeat, no autopilot
            check_pages(chromium, srv.url, sha)
        finally:
            service.close()


def check_pages(chromium: Any, url: str, sha: str) -> None:
    """The Deploy page lists the run and the robot's model; the Drive widget shows what drives."""
    page = chromium.new_page()
    try:
        page.goto(url + "/#/system")
        page.evaluate("""async () => {
            const host = document.createElement('div'); host.id = 'deploy-host'; document.body.append(host);
            const m = await import('/js/pages/deploy.js');
            window.__deployCleanup = await m.mount(host, { params: new URLSearchParams('robot=sim1'), navigate() {} });
        }""")
        page.wait_for_selector("#deploy-runs [data-push='run-tiny']", timeout=10_000)
        assert "not deployable" in page.inner_text("#deploy-runs")  # int8 variant shown, its button withheld
        assert page.query_selector("#deploy-runs [data-push-int8]") is None
        assert page.query_selector("#deploy-runs [data-push-openvino]") is None
        assert "OpenVINO bf16 variant" in page.inner_text("#deploy-runs")
        page.wait_for_function("document.querySelector('#driving-model')?.textContent.includes('netgated:run-tiny')",
                               timeout=10_000)
        assert sha[:12] in page.inner_text("#deploy-robot-info")
        sent = page.evaluate("""async () => {
            const { mountAutopilot } = await import('/js/autopilot_widget.js');
            const sent = [];
            const w = mountAutopilot(document.body, { robotId: 'sim1', sendIntent: (i) => sent.push(i) });
            const robots = await (await fetch('/api/robots')).json();
            w.update(robots.find((r) => r.robot_id === 'sim1').state);
            document.body.dispatchEvent(new KeyboardEvent('keydown', { key: 'p', bubbles: true }));
            return sent;
        }""")
        assert sent == ["autopilot"]
        text = page.inner_text("#autopilot")
        assert "netgated:run-tiny (onnx)" in text and sha[:12] in text and "rad/s" in text
        page.evaluate("window.__deployCleanup()")
    finally:
        page.close()
