"""Autopilot benchmark: full-size NetConEmb and NetGated on this CPU, per backend and variant.

Two measurements per model:

1. ``inference``: one frame per call, median / p90 ms over ``--runs`` calls after warm-up, for
   ONNX Runtime fp32, ONNX Runtime int8-FC (``model_int8fc.onnx``, the export's int8 fully
   connected variant, see server/learn/quantize.py), OpenVINO bf16 (``model.onnx``, the
   ``openvino-bf16`` variant; skipped where OpenVINO is not installed) and TorchScript fp32, at
   1 and 2 threads (``--variants`` picks some).
2. ``loop``: the real agent at 30 Hz in real time on the MuJoCo sim with the threaded
   :class:`~robot_agent.autopilot.AutopilotSource`, driven by an autopilot-mode heartbeat over
   loopback Zenoh for ``--seconds``: the agent's frame rate, the autopilot rate and the latency
   from capture to the command being applied (medians of the agent's State reports). Baseline
   in the same run: the same loop with no model.

Weights are random (the paper's sizes, exported by the real export code): speed does not
depend on the values. Prints one JSON object. Example::

    python bench/bench_autopilot.py --runs 30 --seconds 8
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def time_predictor(predictor: Any, runs: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (240, 240, 3), dtype=np.uint8)
    depth = rng.integers(300, 5000, (240, 240)).astype(np.uint16)
    for _ in range(3):
        predictor.predict(rgb, depth)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        predictor.predict(rgb, depth)
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return {"median_ms": round(statistics.median(ts), 2), "p90_ms": round(ts[int(0.9 * (len(ts) - 1))], 2)}


def loop(source: Any, seconds: float) -> dict[str, Any]:
    """The real agent + sim at 30 Hz real time, autopilot heartbeat at 20 Hz over loopback Zenoh."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.protocol import Command, Keys, Mode, State
    from robot_agent.sim import build_sim
    from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener

    ep = free_tcp_endpoint()
    server = listener(ep).open()
    keys = Keys("bench")
    states: list[State] = []
    sub = server.declare_subscriber(keys.state, lambda s: states.append(State.decode(s.payload.to_bytes())))
    pub = server.declare_publisher(keys.cmd)
    cam, drive, world = build_sim("office", seed=1000, camera_hz=30.0)
    agent = Agent(AgentConfig(robot_id="bench", rate_hz=30, realtime=True), camera=cam, drive=drive,
                  zenoh=connector(ep), world=world, autopilot=source)
    stop = threading.Event()

    def beat() -> None:
        seq = 0
        while not stop.wait(0.05):
            seq += 1
            pub.put(Command(seq, time.time_ns(), 0.1, 0.0, Mode.AUTOPILOT, "bench").encode())

    agent.start()
    t = threading.Thread(target=beat, daemon=True)
    t.start()
    stop.wait(seconds)
    stop.set()
    t.join()
    agent.stop()
    sub.undeclare()
    pub.undeclare()
    server.close()
    warm = [s for s in states if s.stamp_ns - states[0].stamp_ns > 2e9] if states else []
    ap = [s.extra.get("autopilot") or {} for s in warm]
    med = lambda xs: round(statistics.median(xs), 2) if xs else None  # noqa: E731
    return {
        "agent_fps": med([s.fps for s in warm if s.fps]),
        "frames_dropped": warm[-1].frames_dropped - warm[0].frames_dropped if len(warm) > 1 else None,
        "autopilot_hz": med([a["hz"] for a in ap if a.get("hz")]),
        "inference_ms": med([a["inference_ms"] for a in ap if a.get("inference_ms")]),
        "capture_to_applied_ms": med([a["latency_ms"] for a in ap if a.get("latency_ms")]),
        "handoff_to_applied_ms": med([a["handoff_ms"] for a in ap if a.get("handoff_ms")]),
        "moving_share": round(sum(s.stop_reason is None for s in warm) / max(len(warm), 1), 3),
    }


def push(file: Path, chunk_size: int) -> dict[str, Any]:
    """Push ``file`` over loopback Zenoh (shared memory off) to a DeployService; install, no load."""
    from robot_agent.model_receiver import DeployService
    from robot_agent.model_store import ModelStore
    from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener
    from server.link.model_push import agent_models, push_model

    ep = free_tcp_endpoint()
    server = listener(ep).open()
    with tempfile.TemporaryDirectory(prefix="bench-store-") as store:
        svc = DeployService("bench", connector(ep), ModelStore(store))
        svc.start()
        try:
            deadline = time.monotonic() + 10
            while True:  # until the agent's queryable is reachable
                try:
                    agent_models(server, "bench", 0.5)
                    break
                except Exception:  # noqa: BLE001
                    if time.monotonic() > deadline:
                        raise
            marks: list[float] = []
            t0 = time.perf_counter()
            push_model(server, "bench", file, name=file.name, chunk_size=chunk_size,
                       progress=lambda s, n: marks.append(time.perf_counter()) if s == n else None)
            total = time.perf_counter() - t0
        finally:
            svc.close()
            server.close()
    size = file.stat().st_size
    transfer = (marks[-1] - t0) if marks else total
    return {"bytes": size, "chunk_bytes": chunk_size, "total_s": round(total, 2), "transfer_s": round(transfer, 2),
            "mb_per_s": round(size / 1e6 / transfer, 1), "verify_install_s": round(total - transfer, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--models", default="netgated,netconemb")
    ap.add_argument("--skip-loop", action="store_true")
    ap.add_argument("--parts", default="inference,loop,push", help="comma list of inference, loop, push")
    ap.add_argument("--workdir", default=None, help="keep exports here (default: a temp dir)")
    ap.add_argument("--variants", default="onnx_fp32,onnx_int8fc,openvino_bf16,torchscript_fp32",
                    help="comma list of the inference variants to time (onnx_fp32 is the loop's baseline)")
    ap.add_argument("--loop-with", default="fastest,onnx_fp32_t1",
                    help="comma list of <variant>_t<threads> to drive the loop with ('fastest': the fastest timed one)")
    ns = ap.parse_args()
    known = {"onnx_fp32", "onnx_int8fc", "openvino_bf16", "torchscript_fp32"}
    if unknown := set(ns.variants.split(",")) - known:
        ap.error(f"unknown variants {sorted(unknown)}; known: {', '.join(sorted(known))}")

    from robot_agent.autopilot import AutopilotSource, ModelInfo, OnnxPredictor, OpenVinoPredictor, TorchScriptPredictor, file_sha256
    from robot_agent.runtimes import has_openvino
    from server.synthetic.run import make_run

    work = Path(ns.workdir or tempfile.mkdtemp(prefix="bench-autopilot-"))
    out: dict[str, Any] = {"bench": "autopilot", "host": {"cpu": platform.processor() or platform.machine(),
                                                          "cores": os.cpu_count(), "load_avg": os.getloadavg()},
                           "models": {}}
    parts = set(ns.parts.split(","))
    if ns.skip_loop:
        parts.discard("loop")
    out["baseline_loop_no_model"] = loop(None, ns.seconds) if "loop" in parts else None
    for arch in ns.models.split(","):
        run = work / arch
        if not (run / "export" / "model.onnx").exists():
            t0 = time.perf_counter()
            card = make_run(run, arch, "paper", seed=0)
            export_s = time.perf_counter() - t0
        else:
            card, export_s = json.loads((run / "export" / "model_card.json").read_text()), None
        onnx, ts = run / "export" / "model.onnx", run / "export" / "model.ts"
        int8 = run / "export" / "model_int8fc.onnx"
        if not int8.exists():  # an export from before the variant existed
            from server.learn.quantize import quantize_fc

            quantize_fc(onnx, int8)
        res: dict[str, Any] = {"params": card["params"], "export_s": export_s,
                               "bytes": {"onnx": onnx.stat().st_size, "onnx_int8": int8.stat().st_size, "ts": ts.stat().st_size},
                               "inference": {}}
        variants = {"onnx_fp32": lambda th, f=onnx: OnnxPredictor(f, th), "onnx_int8fc": lambda th, f=int8: OnnxPredictor(f, th),
                    "openvino_bf16": lambda th, f=onnx: OpenVinoPredictor(f, th, "bf16"),
                    "torchscript_fp32": lambda th, f=ts: TorchScriptPredictor(f, th)}
        wanted = {"onnx_fp32", *ns.variants.split(",")} - ({"openvino_bf16"} if not has_openvino() else set())
        if "push" in parts:
            res["push"] = push(onnx, 1 << 20)
        if "inference" in parts:
            for name, make in variants.items():
                if name not in wanted:
                    continue
                for th in (1, 2):
                    res["inference"][f"{name}_t{th}"] = time_predictor(make(th), ns.runs)
        best = min(res["inference"], key=lambda k: res["inference"][k]["median_ms"]) if res["inference"] else "onnx_fp32_t1"
        res["fastest"] = best
        if "loop" in parts:
            res["loop"] = {}
            for name in sorted({best if n == "fastest" else n for n in ns.loop_with.split(",")}):
                variant, th = name.rsplit("_t", 1)
                predictor = variants[variant](int(th))
                info = ModelInfo(f"{arch}:{variant}", file_sha256(predictor.path), predictor.backend, str(predictor.path))
                src = AutopilotSource(predictor, info)
                src.ready.wait(60)
                try:
                    res["loop"][name] = loop(src, ns.seconds)
                finally:
                    src.close()
        out["models"][arch] = res
    print(json.dumps(out))


if __name__ == "__main__":
    main()
