"""Paper figures of a run and of a comparison, drawn with matplotlib on a light theme.

Every figure is saved as vector SVG and PDF and as a 300 dpi PNG, with axis labels and units,
so it can go into a paper as it is; the theme, the formats, inlining and zips are
:mod:`server.plots` (re-exported here for the report, the routes and the CLI).

Test-set plots of angular velocity (Figs. 8 and 9) have quantized true values (seven steering
levels), so points would pile up on seven dots: they are drawn with a small, seeded horizontal
jitter and transparency, and their captions say so.

Table 3 (the ablation) and the error per steering level are drawn too, from metrics.json as
:mod:`server.learn.metrics` reads it (the same numbers as the tables beside them).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from server.learn import metrics as M
from server.plots import DPI, FORMATS, PALETTE, Fig, encode, new_figure, parse_formats, save, styled, zip_files

__all__ = ["ABLATION", "DPI", "FORMATS", "Fig", "JITTER", "PER_LEVEL", "ablation_figure", "compare_figures", "encode", "jittered",
           "parse_formats", "per_level_figure", "run_figures", "run_label", "save", "zip_files"]
JITTER = 0.02  # rad/s, uniform half-width; well under half the 0.1 rad/s level spacing
ALPHA = 0.35
LOSS_LABEL = "Huber loss ((rad/s)²)"
W_RAD = "angular velocity (rad/s)"


def jittered(x: Sequence[float] | np.ndarray, seed: int = 0) -> np.ndarray:
    """``x`` plus seeded uniform noise in [-JITTER, JITTER], so quantized values spread out."""
    x = np.asarray(x, dtype=np.float64)
    return x + np.random.default_rng(seed).uniform(-JITTER, JITTER, size=x.shape)


def _loss_axes(ax: Any, runs: list[tuple[str, list[dict[str, Any]], str]]) -> None:
    for label, ep, color in runs:
        x = [e["epoch"] + 1 for e in ep]
        ax.plot(x, [e["train_loss"] for e in ep], color=color, lw=1.4, label=f"{label} train".strip())
        ax.plot(x, [e["val_loss"] for e in ep], color=color, lw=1.4, ls="--", label=f"{label} validation".strip())
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel(LOSS_LABEL)
    ax.legend(loc="upper right")


def _points(ax: Any, y: np.ndarray, yhat: np.ndarray, kind: str, color: str, seed: int) -> None:
    xj = jittered(y, seed)
    if kind == "scatter":
        ax.scatter(xj, yhat, s=10, alpha=ALPHA, color=color, edgecolors="none")
        lo = float(min(y.min(), yhat.min(), -0.3)) - 0.05
        hi = float(max(y.max(), yhat.max(), 0.3)) + 0.05
        ax.plot([lo, hi], [lo, hi], color="#444444", lw=0.9, ls="--", label="y = x")
        ax.set_ylabel(f"predicted {W_RAD}")
        ax.legend(loc="upper left")
    else:
        ax.scatter(xj, y - yhat, s=10, alpha=ALPHA, color=color, edgecolors="none")
        ax.axhline(0.0, color="#444444", lw=0.9, ls="--")
        ax.set_ylabel("residual, true − predicted (rad/s)")
    ax.set_xlabel(f"true {W_RAD}")


JITTER_NOTE = (f"True values are quantized to seven steering levels; points are drawn with a horizontal jitter of "
               f"±{JITTER} rad/s and {int(ALPHA * 100)}% opacity so that overlapping points show as darker areas.")


ABLATION = "ablation"
"""The figure of Table 3: every test type's MAE, RMSE, MedAE and VS (R²), per run."""
PER_LEVEL = "per-level"
"""The figure of the error per steering level."""
ABLATION_METRICS = (("mae", "MAE (rad/s)"), ("rmse", "RMSE (rad/s)"), ("medae", "MedAE (rad/s)"), ("vs_r2", "VS (R²)"))
MODALITY = {"color": "colour only", "depth": "depth only"}


def ablation_entries(metrics: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(test type, Table 2/3 row) in the order the figure draws them: both inputs, then colour
    and depth only per zeroing space (``"colour only, zeroed normalized"``)."""
    out = [("both inputs", metrics["modes"]["both"])]
    for space, block in M.ablation_blocks(metrics).items():
        out += [(f"{MODALITY[k]}, zeroed {space}", block[k]) for k in ("color", "depth")]
    return out


def ablation_value(metrics: dict[str, Any], row: dict[str, Any], key: str) -> float:
    """One metric of one row as the figure draws it: VS only where it is R² (scoring version 2),
    NaN (no bar) otherwise."""
    if key == "vs_r2" and M.scoring_version(metrics) < 2:
        return float("nan")
    v = row.get(key)
    return float("nan") if v is None else float(v)


def ablation_figure(runs: list[tuple[str, dict[str, Any]]]) -> Fig:
    """Table 3 as grouped bars, one panel per metric (MAE, RMSE, MedAE in rad/s; VS as R²), one
    colour per run, the test types along x (both inputs for reference, then each modality alone
    per zeroing space); ``runs`` is (label, metrics.json) of each run."""
    types = list(dict.fromkeys(t for _, m in runs for t, _ in ablation_entries(m)))
    values = [{t: row for t, row in ablation_entries(m)} for _, m in runs]
    fig, axes = new_figure(ncols=2, nrows=2, size=(3.7, 2.5), sharex=True)
    x = np.arange(len(types))
    width = 0.8 / len(runs)
    for ax, (key, ylabel) in zip(axes, ABLATION_METRICS):
        for i, ((label, m), rows) in enumerate(zip(runs, values)):
            h = [ablation_value(m, rows[t], key) if t in rows else np.nan for t in types]
            ax.bar(x - 0.4 + width * (i + 0.5), h, width, color=PALETTE[i % len(PALETTE)], label=label)
        ax.set_ylabel(ylabel)
        ax.axhline(0.0, color="#444444", lw=0.8)
        ax.set_axisbelow(True)
        if key == "vs_r2" and all(M.scoring_version(m) < 2 for _, m in runs):
            ax.text(0.5, 0.5, "no R² (old scoring):\nrescore with steerlab eval", ha="center", va="center", transform=ax.transAxes)
            ax.set_yticks([])
    for ax in axes[2:]:
        ax.set_xticks(x, [t.replace(", zeroed ", "\n").replace(" inputs", "\ninputs") for t in types], fontsize=7)
    fig.supxlabel("test type: the modality kept (under it, the input space the other was zeroed in)", fontsize=9)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper center", ncols=min(len(runs), 3))
    spaces = sorted({s for _, m in runs for s in M.ablation_blocks(m)}, key=lambda s: s != "normalized")
    return Fig(ABLATION, "Ablation (Table 3)",
               "MAE, RMSE and MedAE (rad/s, lower is better) and VS = R² (higher is better) on the test split with both inputs "
               "and with one modality alone, the other zeroed in " + " and in ".join(f"{s} input space" for s in spaces)
               + ("; normalized: the train-split mean image; raw: a black RGB image, depth 0 mm (invalid)" if "raw" in spaces else "")
               + ". VS is left out for metrics of an older scoring, which had no R².", fig)


def per_level_figure(rows: list[dict[str, Any]]) -> Fig:
    """The error per steering level: MAE, RMSE and bias (mean error) per true level in rad/s,
    and the share of frames whose prediction rounds to the true level, with the frame counts."""
    levels = [float(r["level"]) for r in rows]
    x = np.arange(len(rows))

    def val(key: str) -> list[float]:
        return [np.nan if r.get(key) is None else float(r[key]) for r in rows]

    fig, (err, acc) = new_figure(ncols=2, size=(3.9, 3.0))
    err.bar(x - 0.2, val("mae"), 0.4, color=PALETTE[0], label="MAE")
    err.bar(x + 0.2, val("rmse"), 0.4, color=PALETTE[2], label="RMSE")
    err.plot(x, val("bias"), color=PALETTE[1], marker="o", ms=4, lw=1.0, label="bias (predicted − true)")
    err.axhline(0.0, color="#444444", lw=0.8)
    err.set_axisbelow(True)
    acc.set_axisbelow(True)
    err.set_ylabel("error (rad/s)")
    err.legend(loc="best")
    acc.bar(x, val("accuracy"), 0.6, color=PALETTE[4], label="quantized accuracy")
    acc.set_ylim(0, 1.15)
    acc.set_ylabel("quantized accuracy (share of frames)")
    for i, r in enumerate(rows):
        acc.text(i, (r.get("accuracy") or 0.0) + 0.02, f"n={r['n']}", ha="center", va="bottom", fontsize=6.5)
    for ax in (err, acc):
        ax.set_xticks(x, [f"{v:+.1f}" for v in levels])
        ax.set_xlabel("true steering level (rad/s)")
    return Fig(PER_LEVEL, "Error per steering level",
               "Left: MAE and RMSE (bars) and bias, the mean of predicted − true (line), of the test frames at each true "
               "steering level, in rad/s. Right: the share of those frames whose prediction rounds to their level, with the "
               "number of frames n; a level without frames has no bar.", fig)


CLOSED_LOOP_RATES = "closedloop-rates"
SCORED_ON = "scored-on-"
"""Name prefix of the confusion figures of a run scored on other datasets (then the dataset id)."""
"""The run's figure of its latest closed-loop rates with their intervals, beside the expert's."""


@styled
def run_figures(d: dict[str, Any]) -> list[Fig]:
    """Figures of one run (``report.collect`` output): loss (Fig. 7), gates (Fig. 6),
    scatter (Fig. 8), residuals (Fig. 9), the confusion matrix of quantized predictions, the
    ablation (Table 3), the error per steering level, the latest closed-loop rates with their 95 % intervals (with the expert's) and, for a run of a
    DAgger chain, the chain's curve so far."""
    out: list[Fig] = []
    ep = d["epochs"]
    if ep:
        fig, (ax,) = new_figure()
        _loss_axes(ax, [("", ep, PALETTE[0])])
        out.append(Fig("loss", "Loss curves (Fig. 7)", "Huber loss per epoch on the training and validation splits "
                       "(log scale).", fig))
        if any(e.get("gates") for e in ep):
            fig, (ax,) = new_figure()
            x = [e["epoch"] + 1 for e in ep]
            g = [e.get("gates") or [np.nan, np.nan] for e in ep]
            ax.plot(x, [v[0] for v in g], color=PALETTE[0], lw=1.4, label="w_rgb")
            ax.plot(x, [v[1] for v in g], color=PALETTE[1], lw=1.4, ls="--", label="w_depth")
            ax.set_xlabel("epoch")
            ax.set_ylabel("gate weight (0–1)")
            ax.legend(loc="best")
            out.append(Fig("gates", "Gate weights (Fig. 6)", "NetGated's gate weights, mean over the validation split, "
                           "per epoch.", fig))
    elif d["steps"]:
        s = d["steps"][:: max(1, len(d["steps"]) // 500)]
        fig, (ax,) = new_figure()
        ax.plot([e["step"] for e in s], [e["loss"] for e in s], color=PALETTE[0], lw=1.2)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel(LOSS_LABEL)
        out.append(Fig("loss", "Loss curve", "Huber loss per training step (log scale); no epoch finished yet.", fig))
    p = d["predictions"]
    if p is not None:
        y, yhat = np.asarray(p["y_true"], np.float64), np.asarray(p["pred_both"], np.float64)
        n = len(y)
        for name, title, what in (("scatter", "True vs predicted (Fig. 8)", "Predicted against true angular velocity"),
                                  ("residuals", "Residuals (Fig. 9)", "Residuals (true − predicted) against true angular velocity")):
            fig, (ax,) = new_figure(size=(4.2, 3.6))
            _points(ax, y, yhat, name, PALETTE[0] if name == "scatter" else PALETTE[1], seed=0)
            out.append(Fig(name, title, f"{what} on the test split ({n} frames). {JITTER_NOTE}", fig))
    m = d["metrics"]
    if m and m.get("confusion"):
        out.append(_confusion(m["confusion"]["counts"], m["confusion"]["levels"]))
    if m and m.get("modes"):
        out.append(ablation_figure([(run_label(d), m)]))
    if m and m.get("per_level"):
        out.append(per_level_figure(m["per_level"]))
    cl = d.get("closedloop") or {}
    if (cl.get("aggregate") or {}).get("collisions_per_100m_ci"):
        from server.closedloop.figures import rates_figure

        rates = rates_figure({d.get("run") or "this run": cl["aggregate"], **({"expert": cl["expert"]} if cl.get("expert") else {})})
        rates.name = CLOSED_LOOP_RATES
        out.append(rates)
    for s in d.get("scored_on") or []:
        ds = s["dataset"]
        fig = _confusion(s["confusion"]["counts"], s["confusion"]["levels"])
        fig.name = f"{SCORED_ON}{ds['id']}"
        fig.title = f"Confusion on {ds['id']}"
        fig.caption = (f"The {ds.get('frames')} frames of dataset {ds['id']}" + (f" ({ds['name']})" if ds.get("name") else "")
                       + f", {ds.get('label') or 'applied'} labels (rows), against the run's prediction rounded to the nearest "
                       "level (columns): scored with `steerlab eval RUN --on`.")
        out.append(fig)
    if d.get("dagger") and d["dagger"].get("curve"):
        from server.closedloop.figures import curve_figure

        out.append(curve_figure(d["dagger"]["curve"], d["dagger"].get("expert")))
    return out


def _confusion(counts: list[list[int]], levels: Sequence[float]) -> Fig:
    fig, (ax,) = new_figure(size=(4.2, 3.6))
    c = np.asarray(counts, dtype=np.int64)
    im = ax.imshow(c, cmap="Blues", vmin=0)
    ticks = [f"{v:+.1f}" for v in levels]
    ax.set_xticks(range(len(levels)), ticks)
    ax.set_yticks(range(len(levels)), ticks)
    ax.grid(False)
    top = max(int(c.max()), 1)
    for i in range(c.shape[0]):
        for j in range(c.shape[1]):
            ax.text(j, i, str(c[i, j]), ha="center", va="center", fontsize=7, color="white" if c[i, j] > top / 2 else "#111111")
    ax.set_xlabel("predicted level (rad/s)")
    ax.set_ylabel("true level (rad/s)")
    fig.colorbar(im, ax=ax, label="frames")
    return Fig("confusion", "Confusion matrix of quantized predictions",
               "Test frames per true steering level (rows) and prediction rounded to the nearest level (columns).", fig)


def run_label(d: dict[str, Any]) -> str:
    """How a run is named in comparisons: its model and id."""
    return f"{d['config'].get('model', '?')} ({d['run']})"


@styled
def compare_figures(data: list[dict[str, Any]]) -> list[Fig]:
    """Figures that overlay several runs where the paper does: loss curves of all runs on one
    axes (Fig. 7), scatter and residuals side by side with shared axes (Figs. 8 and 9), and the
    ablation (Table 3) of every evaluated run as grouped bars."""
    out: list[Fig] = []
    with_ep = [(run_label(d), d["epochs"], PALETTE[i % len(PALETTE)]) for i, d in enumerate(data) if d["epochs"]]
    if with_ep:
        fig, (ax,) = new_figure(size=(6.0, 3.6))
        _loss_axes(ax, with_ep)
        out.append(Fig("loss", "Loss curves (Fig. 7)", "Huber loss per epoch of every run: training solid, validation "
                       "dashed (log scale).", fig))
    with_p = [(i, d) for i, d in enumerate(data) if d["predictions"] is not None]
    for name, title, what in (("scatter", "True vs predicted (Fig. 8)", "Predicted against true angular velocity"),
                              ("residuals", "Residuals (Fig. 9)", "Residuals (true − predicted) against true angular velocity")):
        if not with_p:
            break
        fig, axes = new_figure(ncols=len(with_p), size=(3.6, 3.4), sharex=True, sharey=True)
        for ax, (i, d) in zip(axes, with_p):
            p = d["predictions"]
            _points(ax, np.asarray(p["y_true"], np.float64), np.asarray(p["pred_both"], np.float64), name,
                    PALETTE[i % len(PALETTE)], seed=i)
            ax.set_title(run_label(d))
        out.append(Fig(name, title, f"{what} on each run's test split, side by side with shared axes. {JITTER_NOTE}", fig))
    with_m = [(run_label(d), d["metrics"]) for d in data if d["metrics"] and d["metrics"].get("modes")]
    if with_m:
        out.append(ablation_figure(with_m))
    return out


