"""Paper figures of a run and of a comparison, drawn with matplotlib on a light theme.

Every figure is saved as vector SVG and PDF and as a 300 dpi PNG, with axis labels and units,
so it can go into a paper as it is; the theme, the formats, inlining and zips are
:mod:`server.plots` (re-exported here for the report, the routes and the CLI).

Test-set plots of angular velocity (Figs. 8 and 9) have quantized true values (seven steering
levels), so points would pile up on seven dots: they are drawn with a small, seeded horizontal
jitter and transparency, and their captions say so.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from server.plots import DPI, FORMATS, PALETTE, Fig, encode, new_figure, parse_formats, save, styled, zip_files

__all__ = ["DPI", "FORMATS", "Fig", "JITTER", "compare_figures", "encode", "jittered", "parse_formats", "run_figures", "run_label",
           "save", "zip_files"]
JITTER = 0.02  # rad/s, uniform half-width; well under half the 0.1 rad/s level spacing
ALPHA = 0.35
LOSS_LABEL = "Huber loss ((rad/s)²)"
W_RAD = "angular velocity (rad/s)"


def jittered(x: Sequence[float], seed: int = 0) -> np.ndarray:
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


CLOSED_LOOP_RATES = "closedloop-rates"
"""The run's figure of its latest closed-loop rates with their intervals, beside the expert's."""


@styled
def run_figures(d: dict[str, Any]) -> list[Fig]:
    """Figures of one run (``report.collect`` output): loss (Fig. 7), gates (Fig. 6),
    scatter (Fig. 8), residuals (Fig. 9), the confusion matrix of quantized predictions, the
    latest closed-loop rates with their 95 % intervals (with the expert's) and, for a run of a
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
    cl = d.get("closedloop") or {}
    if (cl.get("aggregate") or {}).get("collisions_per_100m_ci"):
        from server.closedloop.figures import rates_figure

        rates = rates_figure({d.get("run") or "this run": cl["aggregate"], **({"expert": cl["expert"]} if cl.get("expert") else {})})
        rates.name = CLOSED_LOOP_RATES
        out.append(rates)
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
    axes (Fig. 7), and scatter and residuals side by side with shared axes (Figs. 8 and 9)."""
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
    return out


