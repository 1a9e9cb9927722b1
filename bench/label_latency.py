"""Measure the label latency of sim recordings: frame -> the command given in response to it.

Records short expert-driven sessions faster than real time (deterministic) in a few worlds and
rates, then compares each frame's expert decision (``FrameInfo.expert_angular``, the expert's plan
from the world at capture) with the applied labels of the frames after it
(:func:`server.curate.labels.response_lag`). Prints JSON: the best lag per world and rate, and the
agreement per lag. Usage: ``python bench/label_latency.py [--minutes 0.5] [--rates 10,30]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, default=0.5)
    ap.add_argument("--rates", default="10,30")
    ap.add_argument("--worlds", default="office,corridor,crowd")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--reaction-delay", type=float, default=0.25)
    args = ap.parse_args()

    from server.catalog import Catalog
    from server.curate.frames import load_index
    from server.curate.labels import response_lag
    from server.recording import RecordingManager
    from server.recording.collect import CollectConfig, collect
    from server.settings import DataDir

    out: dict[str, object] = {"load_avg_start": os.getloadavg(), "reaction_delay_s": args.reaction_delay, "runs": []}
    pooled: dict[float, list[dict[str, object]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = DataDir(Path(tmp)).ensure()
        catalog = Catalog(paths.catalog)
        rec = RecordingManager(paths, catalog)
        for rate in [float(r) for r in args.rates.split(",")]:
            for world in args.worlds.split(","):
                cfg = CollectConfig(seconds=args.minutes * 60, world=world, seed=args.seed, speed=0, rate_hz=rate,
                                    reaction_delay_s=args.reaction_delay)
                summary = collect(rec, cfg)
                assert summary is not None
                idx = load_index(paths.root / summary["path"], None)
                lag = response_lag(idx.capture_ns, idx.angular, idx.expert_angular)
                pooled.setdefault(rate, []).append(lag)
                out["runs"].append({"world": world, "rate_hz": rate, "frames": idx.n, "best": lag["best"]})  # type: ignore[attr-defined]
        catalog.close()
    summary_by_rate = {}
    for rate, lags in pooled.items():
        agree = np.mean([[r["agreement"] for r in lag["by_lag"]] for lag in lags], axis=0)  # type: ignore[index]
        best = int(np.argmax(agree))
        period = float(np.median([lag["period_ms"] for lag in lags]))
        summary_by_rate[str(rate)] = {"best_lag_frames": best, "best_lag_ms": round(best * period, 1),
                                      "agreement_at_best": round(float(agree[best]), 4),
                                      "agreement_at_0": round(float(agree[0]), 4),
                                      "agreement_by_lag": [round(float(x), 4) for x in agree]}
    out["by_rate"] = summary_by_rate
    out["load_avg_end"] = os.getloadavg()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
