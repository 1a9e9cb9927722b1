"""The paper's Tables 2 and 3, and Markdown tables that put a reproduction's runs beside them.

A reproduction is read against the published numbers row by row, so ``steerlab report A B
--compare`` writes ``<name>.md``: for each net, the paper's row and each run's row, in the
paper's units (errors x10^3 rad/s, VS as R^2). The paper timed inference on its own hardware;
the runs' column is the mean forward time of a batch of 5 on the machine that scored them, named
in the table so the two are never mistaken for a like-for-like comparison.
"""

from __future__ import annotations

from typing import Any

from . import metrics as M

#: Table 2 of the paper (test split): MAE, RMSE, MedAE (x10^3 rad/s), VS, inference ms (batch 5).
PAPER_TABLE2: dict[str, tuple[float, float, float, float, float]] = {
    "netconemb": (5.13, 24.16, 0.06, 0.93, 34.511),
    "netgated": (6.11, 25.49, 0.08, 0.92, 41.518),
}
#: Table 3 of the paper (the other modality zeroed): MAE, RMSE, MedAE (x10^3 rad/s), VS.
PAPER_TABLE3: dict[tuple[str, str], tuple[float, float, float, float]] = {
    ("netconemb", "color"): (5.47, 24.77, 0.05, 0.93),
    ("netconemb", "depth"): (10.26, 38.56, 0.4, 0.82),
    ("netgated", "color"): (7.58, 26.88, 0.75, 0.91),
    ("netgated", "depth"): (12.25, 45.16, 0.18, 0.75),
}
NET_NAMES = {"netconemb": "NetConEmb", "netgated": "NetGated"}
MODALITY_NAMES = {"color": "Color images", "depth": "Depth images"}


def _num(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _errors(row: dict[str, Any]) -> list[str]:
    return [_num(1e3 * row["mae"]), _num(1e3 * row["rmse"]), _num(1e3 * row["medae"])]


def _vs(m: dict[str, Any], row: dict[str, Any]) -> str:
    """R^2 where the run was scored with it; older scorings had no R^2 and say so."""
    return _num(row["vs_r2"], 3) if M.scoring_version(m) >= 2 else "rescore"


def _blocks(m: dict[str, Any]) -> dict[str, dict[str, Any]]:
    if m.get("ablation"):
        return dict(m["ablation"])
    return {"normalized": {"color": m["modes"]["color"], "depth": m["modes"]["depth"]}}


def table2_markdown(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """Table 2: per net, the paper's row, then each run of that net (label, metrics.json)."""
    lines = [_row(["Net", "source", "MAE ×10³", "RMSE ×10³", "MedAE ×10³", "VS (R²)", "inference ms, batch 5"]),
             _row(["---", "---", "---:", "---:", "---:", "---:", "---:"])]
    for arch, name in NET_NAMES.items():
        mae, rmse, medae, vs, ms = PAPER_TABLE2[arch]
        lines.append(_row([name, "paper", _num(mae), _num(rmse), _num(medae), _num(vs), f"{ms:.1f} (paper's hardware)"]))
        for label, m in runs:
            if m.get("arch") != arch:
                continue
            inf = m.get("inference") or {}
            fwd = inf.get("forward") or {}
            timed = f"{_num(fwd.get('mean_ms'), 1)} ({inf.get('name', '?')}, {inf.get('precision', inf.get('amp', '?'))})"
            lines.append(_row([name, label, *_errors(m["modes"]["both"]), _vs(m, m["modes"]["both"]), timed]))
    return "\n".join(lines)


def table3_markdown(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """Table 3: per net and kept modality, the paper's row, then each run in each zeroing space."""
    lines = [_row(["Net", "test type", "source", "zeroed in", "MAE ×10³", "RMSE ×10³", "MedAE ×10³", "VS (R²)"]),
             _row(["---", "---", "---", "---", "---:", "---:", "---:", "---:"])]
    for arch, name in NET_NAMES.items():
        for kept, test in MODALITY_NAMES.items():
            mae, rmse, medae, vs = PAPER_TABLE3[(arch, kept)]
            lines.append(_row([name, test, "paper", "–", _num(mae), _num(rmse), _num(medae), _num(vs)]))
            for label, m in runs:
                if m.get("arch") != arch:
                    continue
                for space, block in _blocks(m).items():
                    lines.append(_row([name, test, label, space, *_errors(block[kept]), _vs(m, block[kept])]))
    return "\n".join(lines)


def side_by_side_markdown(runs: list[tuple[str, dict[str, Any]]]) -> str:
    """Both tables with a heading each, for a reproduction's write-up."""
    return ("### Table 2: test metrics\n\n" + table2_markdown(runs)
            + "\n\n### Table 3: one modality zeroed\n\n" + table3_markdown(runs) + "\n")
