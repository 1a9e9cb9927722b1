"""Automated DAgger: the β schedule, and one iteration end to end (stopped, then resumed as a server job; the run page)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from server.dagger.loop import DaggerConfig, new_dagger_id, run_dagger, with_recording
from server.closedloop.episodes import Mixing


def test_beta_schedule_and_roll_out_seeds() -> None:
    cfg = DaggerConfig(from_run="r", iterations=3, suite="quick", rollouts=4)
    assert [cfg.beta(i) for i in (1, 2, 3)] == [0.5, 0.25, 0.125]
    pairs = [p for i in (1, 2, 3) for p in cfg.rollout_pairs(i, ["office", "crowd"])]
    assert len(set(pairs)) == 12 and all(500 <= s < 1000 for _, s in pairs)  # training seeds, never the suite's
    with pytest.raises(ValueError, match="training range"):
        DaggerConfig(from_run="r", iterations=50, rollouts=100)
    with pytest.raises(ValueError, match="amp must be"):
        DaggerConfig(from_run="r", amp="int8")
    with pytest.raises(ValueError, match="backend must be"):
        DaggerConfig(from_run="r", backend="tensorrt")
    with pytest.raises(ValueError, match="dataset_rate_hz"):
        DaggerConfig(from_run="r", dataset_rate_hz=0.0)
    with pytest.raises(ValueError, match="expert_view must be"):
        DaggerConfig(from_run="r", expert_view="xray")
    assert DaggerConfig(from_run="r").dataset_rate_hz == 10.0
    m = Mixing(0.25, seed=7)
    draws = [m.expert_drives(t / 10) for t in range(4000)]  # 400 one-second segments
    assert all(len(set(draws[k:k + 10])) == 1 for k in range(0, 4000, 10))  # one draw per segment
    assert 0.15 < np.mean(draws) < 0.35
    assert draws == [Mixing(0.25, seed=7).expert_drives(t / 10) for t in range(4000)]  # seeded


@pytest.mark.timeout(900)  # about 2 min of sim and a tiny training on an idle 2-core machine; more under load
def test_one_dagger_iteration_end_to_end(live_server: Any, chromium: Any) -> None:
    from server.catalog import runs as R
    from server.catalog import sessions as S
    from server.synthetic.run import make_run

    s = live_server.services
    make_run(s.paths.runs / "base", "netgated", "tiny")
    base_cfg = s.paths.runs / "base" / "config.json"
    base_cfg.write_text(json.dumps({**json.loads(base_cfg.read_text()), "augment": ["mirror"]}))  # inherited by each iteration
    R.create_run(s.catalog, "base", "untrained", None, "netgated", {"model": "netgated", "preset": "tiny"})
    # Iteration 0 (the start and the expert on the suite), then a stop; the server's job resumes the chain.
    # The untrained base is fp32; the chain retrains in bf16, drives with OpenVINO, and its roll-outs'
    # expert sees only its camera view (its options).
    cfg = DaggerConfig(from_run="base", iterations=1, suite="quick", rollouts=1, seconds=4, epochs=1, workers=1,
                       amp="bf16", backend="openvino", expert_view="camera", dagger_id=new_dagger_id())
    stopped = run_dagger(cfg, s.paths.root, should_stop=lambda: True)
    assert stopped["status"] == "stopped" and [it["iteration"] for it in stopped["iterations"]] == [0]
    with httpx.Client(base_url=live_server.url, timeout=10) as http:
        assert http.post("/api/runs/base/dagger", json={"iterations": 0}).status_code == 422
        assert http.post("/api/runs/nope/dagger", json={}).status_code == 404
        assert http.post("/api/runs/base/dagger", json={"iterations": 1, "typo": 1}).status_code == 422
        assert http.post("/api/runs/base/dagger", json={"backend": "tensorrt"}).status_code == 422
        # resumed without recording its suites (what `steerlab dagger --resume ID --no-record-suites` queues)
        job = s.jobs.submit("dagger", asdict(with_recording(cfg, False)), "base")
        done = s.jobs.wait(job.id, timeout=1200)
        assert done.status == "done", (done.error, Path(done.log_path).read_text()[-3000:])
        base = http.get("/api/runs/base").json()
        chain = base["dagger"]
        assert [p["iteration"] for p in chain["curve"]] == [0, 1] and chain["suite"]["tag"] == "quick@v1"
        assert chain["id"] == cfg.dagger_id and chain["curve"][0] == stopped["iterations"][0]["point"]  # resumed, not redone
        it1 = chain["curve"][1]["run"]
        run = http.get(f"/api/runs/{it1}").json()
        lineage = run["lineage"]
        assert lineage["parent_run"] == "base" and lineage["iteration"] == 1 and lineage["beta"] == 0.5
        assert run["config"]["init_from"].endswith("base/best.pt")  # warm-started from the previous iteration
        assert run["config"]["amp"] == "bf16" and run["config"]["augment"] == ["mirror"]
        assert run["closedloop"]["suite"]["tag"] == "quick@v1" and run["closedloop"]["expert"] is not None
        assert run["closedloop"]["settings"]["backend"] == "openvino"
        svg = http.get(f"/api/runs/{it1}/dagger.svg")
        assert svg.status_code == 200 and "<svg" in svg.text and "DAgger iteration" in svg.text and "Matplotlib" in svg.text
        assert http.get("/api/runs/base/nope.svg").status_code in (404, 405)
    # The roll-out is an ordinary session with its lineage, and the iteration's dataset holds it, expert-labelled.
    (sid,) = lineage["sessions"]
    row = S.get(s.catalog, sid)
    assert row.metadata["dagger"] == chain["id"] and row.metadata["iteration"] == 1 and row.seed >= 500
    assert row.metadata["expert_view"] == "camera"
    card = json.loads((s.paths.datasets / lineage["dataset"] / "card.json").read_text())
    assert card["label"] == "expert" and [c["id"] for c in card["sessions"]] == [sid]
    assert card["frames_kept"]["max_rate_hz"] == 10.0 and card["sessions"][0]["dropped_by_rate"] > 0  # 30 Hz roll-out, 10 kept
    suite_sessions = S.list_sessions(s.catalog)
    tagged = [r for r in suite_sessions if r.metadata.get("suite") == "quick@v1"]
    # 3 episodes each, once; iteration 1's suite, not recorded, still gave its point and figures
    assert sorted(r.metadata["driver"] for r in tagged) == sorted(["base", "expert"] * 3)
    assert chain["curve"][1]["distance_m"] > 0
    report = (s.paths.root / "dagger" / chain["id"] / "report.html").read_text()
    assert "exact Poisson" in report and it1 in report
    # The run's page: closed-loop figures, the curve, the lineage, and the DAgger button.
    ctx = chromium.new_context(viewport={"width": 1200, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"{live_server.url}/#/run?id={it1}")
        page.wait_for_function("() => document.querySelector('#dagger-curve')?.naturalWidth > 0", timeout=15000)
        assert "iteration 1: from run base" in page.inner_text("#run-lineage")
        assert "collisions per 100 m" in page.inner_text("body")
        page.click(".dagger-form summary")
        page.fill("#dagger-iterations", "0")
        page.click("#dagger-start")
        page.wait_for_function("() => document.querySelector('#dagger-status').textContent.length > 0", timeout=10000)
        refused = page.inner_text("#dagger-status")
        assert "queued" not in refused  # refused: 0 iterations
        page.fill("#dagger-iterations", "1")
        page.select_option("#dagger-suite", "quick")
        page.select_option("#dagger-amp", "bf16")
        page.select_option("#dagger-backend", "openvino")
        page.fill("#dagger-rate", "0")  # every frame
        page.uncheck("#dagger-record-suites")
        page.select_option("#dagger-expert-view", "camera")
        page.check("#dagger-prune-datasets")
        page.click("#dagger-start")
        page.wait_for_function(f"() => !['', {json.dumps(refused)}].includes(document.querySelector('#dagger-status')?.textContent)",
                               timeout=10000)
        assert page.inner_text("#dagger-status").startswith("queued"), page.inner_text("#dagger-status")
        assert errors == [], errors
    finally:
        ctx.close()
    from server.catalog import jobs as J

    queued = sorted((j for j in J.list_jobs(s.catalog) if j.kind == "dagger"), key=lambda j: j.id)
    assert len(queued) == 2 and queued[-1].args["from_run"] == it1 and queued[-1].args["suite"] == "quick"
    assert (queued[-1].args["amp"], queued[-1].args["backend"]) == ("bf16", "openvino")
    assert queued[-1].args["dataset_rate_hz"] is None and queued[-1].args["record_suites"] is False
    assert queued[-1].args["expert_view"] == "camera" and queued[-1].args["prune_datasets"] is True
    assert queued[-1].args["dagger_id"].startswith("dagger-")  # a requeued job resumes its own chain
    s.jobs.cancel(queued[-1].id)


def test_a_chain_from_before_the_rate_cap_resumes_with_every_frame(tmp_path: Path) -> None:
    from server.dagger.loop import config_of

    cfg = DaggerConfig(from_run="r", dagger_id="dagger-old")
    old = {k: v for k, v in asdict(cfg).items() if k != "dataset_rate_hz"}
    (tmp_path / "dagger" / "dagger-old").mkdir(parents=True)
    (tmp_path / "dagger" / "dagger-old" / "dagger.json").write_text(json.dumps({"config": old}))
    assert config_of(tmp_path, "dagger-old").dataset_rate_hz is None  # its earlier iterations aggregated every frame


def test_a_resumed_chain_may_stop_recording_its_suites_and_nothing_else(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from server.catalog import Catalog
    from server.catalog import jobs as J
    from server.cli import main

    cfg = DaggerConfig(from_run="r", dagger_id="dagger-disk", epochs=3)
    (tmp_path / "dagger" / "dagger-disk").mkdir(parents=True)
    (tmp_path / "dagger" / "dagger-disk" / "dagger.json").write_text(json.dumps({"config": asdict(cfg)}))
    for flag, recorded in (([], True), (["--no-record-suites"], False)):
        out = CliRunner().invoke(main, ["dagger", "--resume", "dagger-disk", *flag, "--epochs", "99", "--queue",
                                        "--data-dir", str(tmp_path)])
        assert out.exit_code == 0, out.output
        cat = Catalog(tmp_path / "catalog.db")
        job = J.get_job(cat, json.loads(out.output)["job_id"])
        cat.close()
        assert job is not None and job.args["record_suites"] is recorded
        assert job.args["prune_datasets"] is False  # the chain's own setting
        assert job.args["epochs"] == 3  # the chain's own settings: only recording and pruning may change
    out = CliRunner().invoke(main, ["dagger", "--resume", "dagger-disk", "--prune-datasets", "--queue", "--data-dir", str(tmp_path)])
    assert out.exit_code == 0, out.output
    cat = Catalog(tmp_path / "catalog.db")
    job = J.get_job(cat, json.loads(out.output)["job_id"])
    cat.close()
    assert job is not None and job.args["prune_datasets"] is True and job.args["record_suites"] is True


def test_warm_start_and_a_start_without_expert_labels_is_refused(tmp_path: Path) -> None:
    """`init_from` starts training from the parent's weights (lr 0 keeps them); DAgger refuses, before any
    roll-out, a run whose sessions carry no expert labels."""
    import torch

    from server.catalog import Catalog
    from server.synthetic.run import make_run
    from server.curate.library import Library
    from server.synthetic.session import record_session
    from server.datasets.build import BuildConfig, build_dataset
    from server.learn.config import TrainConfig
    from server.learn.train import train
    from server.settings import DataDir

    paths = DataDir(tmp_path).ensure()
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 60, seed=5)  # no sim expert: no expert labels
    ds = build_dataset(Library(paths, cat), BuildConfig(sessions=[sid], split="random", latency_shift_ms=0.0))
    make_run(paths.runs / "parent", "netgated", "tiny", seed=3, export=False)
    child = paths.runs / "child"
    cfg = TrainConfig(dataset=str(paths.datasets / ds.id), model="netgated", preset="tiny", epochs=1, lr=0.0,
                      device="cpu", amp="off", init_from=str(paths.runs / "parent" / "best.pt"))
    train(cfg, child)
    parent_w = torch.load(paths.runs / "parent" / "best.pt", weights_only=False)["state_dict"]
    child_w = torch.load(child / "best.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(parent_w[k], child_w[k]) for k in parent_w if k.endswith("weight"))
    (child / "export").mkdir()  # so that DAgger does not export it first
    with pytest.raises(ValueError, match="cannot aggregate.*carries no expert labels"):
        run_dagger(DaggerConfig(from_run="child", iterations=1, suite="quick", rollouts=1, seconds=2), paths.root)
    assert not (paths.root / "closedloop").exists() and len(list(paths.recordings.glob("*.mcap"))) == 1  # nothing ran


def test_pruning_deletes_the_last_iterations_aggregate_and_keeps_a_card_that_rebuilds_it(tmp_path: Path) -> None:
    """``prune_datasets``: before iteration i aggregates, iteration i-1's dataset goes (its card kept);
    the starting run's dataset is never touched; the kept card rebuilds the same content hash."""
    from server.catalog import Catalog
    from server.catalog import datasets as D
    from server.curate.library import Library
    from server.dagger.loop import _prune_previous
    from server.datasets.build import BuildConfig, build_dataset, config_from_card
    from server.settings import DataDir
    from server.synthetic.session import record_session

    paths = DataDir(tmp_path).ensure()
    cat = Catalog(paths.catalog)
    try:
        sid = record_session(paths, cat, 30)
        lib = Library(paths, cat)
        start = build_dataset(lib, BuildConfig(sessions=[sid], name="start", split="random"))
        it1 = build_dataset(lib, BuildConfig(sessions=[sid], name="dagger-x iteration 1", split="random", seed=1))
        out = tmp_path / "dagger" / "dagger-x"
        out.mkdir(parents=True)
        events: list[dict[str, Any]] = []
        state: dict[str, Any] = {"iterations": [{"iteration": 0, "dataset": None}, {"iteration": 1, "dataset": it1.id}]}
        _prune_previous(paths, cat, {"iterations": state["iterations"][:1]}, out, events.append)  # iteration 0: nothing to prune
        assert D.get(cat, it1.id) is not None and events == []
        _prune_previous(paths, cat, state, out, events.append)
        assert D.get(cat, it1.id) is None and not (paths.datasets / it1.id).exists()
        assert D.get(cat, start.id) is not None and (paths.datasets / start.id).exists()
        assert state["iterations"][1]["dataset_pruned"] is True
        assert events and events[0]["type"] == "pruned" and events[0]["dataset"] == it1.id and events[0]["bytes"] > 0
        card = json.loads((out / "datasets" / f"{it1.id}.card.json").read_text())
        again = build_dataset(lib, config_from_card(card))
        assert again.hash == it1.hash  # rebuilt from the recordings, bit for bit
        _prune_previous(paths, cat, {"iterations": [{"iteration": 2, "dataset": "ds-gone"}]}, out, events.append)
        assert len(events) == 1  # an aggregate already gone is passed over
    finally:
        cat.close()


def test_a_resumed_chain_may_turn_pruning_on() -> None:
    cfg = DaggerConfig(from_run="r", dagger_id="d", epochs=3)
    assert with_recording(cfg, None, True).prune_datasets is True
    assert with_recording(cfg, None, None) == cfg
    assert with_recording(cfg, False, True) == DaggerConfig(from_run="r", dagger_id="d", epochs=3, record_suites=False,
                                                            prune_datasets=True)
