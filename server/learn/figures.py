"""Paper figures of a run and of a comparison, drawn with matplotlib on a light theme.

Every figure is saved as vector SVG and PDF and as a 300 dpi PNG, with axis labels and units,
so it can go into a paper as it is. Figures are built on ``matplotlib.figure.Figure`` with the
Agg canvas, never through ``pyplot``: no global state, safe in the web process and in threads.
matplotlib is imported when a figure is drawn, so importing this module costs nothing.

Test-set plots of angular velocity (Figs. 8 and 9) have quantized true values (seven steering
levels), so points would pile up on seven dots: they are drawn with a small, seeded horizontal
jitter and transparency, and their captions say so.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

FORMATS = ("svg", "pdf", "png")
DPI = 300
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
JITTER = 0.02  # rad/s, uniform half-width; well under half the 0.1 rad/s level spacing
ALPHA = 0.35
STYLE = {
    "figure.facecolor": "white", "axes.facecolor": "white", "savefig.facecolor": "white",
    "axes.edgecolor": "#333333", "axes.labelcolor": "#111111", "text.color": "#111111",
    "xtick.color": "#333333", "ytick.color": "#333333", "axes.grid": True, "grid.color": "#dddddd",
    "grid.linewidth": 0.6, "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
    "legend.frameon": False, "svg.fonttype": "none", "svg.hashsalt": "steerlab", "pdf.fonttype": 42,
}
LOSS_LABEL = "Huber loss ((rad/s)²)"
W_RAD = "angular velocity (rad/s)"


@dataclass
class Fig:
    """One figure: file stem, title (as the report heads it), caption, and the matplotlib Figure."""

    name: str
    title: str
    caption: str
    figure: Any


def _figure(ncols: int = 1, size: tuple[float, float] = (5.0, 3.2), **subplot_kw: Any) -> tuple[Any, Any]:
    """A light-themed Figure with ``ncols`` axes side by side (shared axes when asked)."""
    import matplotlib
    from matplotlib.figure import Figure

    with matplotlib.rc_context(STYLE):
        fig = Figure(figsize=(size[0] * ncols if ncols > 1 else size[0], size[1]), layout="constrained")
        axes = fig.subplots(1, ncols, squeeze=False, **subplot_kw)[0]
    return fig, list(axes)


def _styled(fn: Any) -> Any:
    """Run a drawing function under the light style (rcParams apply when artists are made)."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import matplotlib

        with matplotlib.rc_context(STYLE):
            return fn(*args, **kwargs)

    wrapper.__doc__ = fn.__doc__
    wrapper.__name__ = fn.__name__
    return wrapper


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


@_styled
def run_figures(d: dict[str, Any]) -> list[Fig]:
    """Figures of one run (``report.collect`` output): loss (Fig. 7), gates (Fig. 6),
    scatter (Fig. 8), residuals (Fig. 9) and the confusion matrix of quantized predictions."""
    out: list[Fig] = []
    ep = d["epochs"]
    if ep:
        fig, (ax,) = _figure()
        _loss_axes(ax, [("", ep, PALETTE[0])])
        out.append(Fig("loss", "Loss curves (Fig. 7)", "Huber loss per epoch on the training and validation splits "
                       "(log scale).", fig))
        if any(e.get("gates") for e in ep):
            fig, (ax,) = _figure()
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
        fig, (ax,) = _figure()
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
            fig, (ax,) = _figure(size=(4.2, 3.6))
            _points(ax, y, yhat, name, PALETTE[0] if name == "scatter" else PALETTE[1], seed=0)
            out.append(Fig(name, title, f"{what} on the test split ({n} frames). {JITTER_NOTE}", fig))
    m = d["metrics"]
    if m and m.get("confusion"):
        out.append(_confusion(m["confusion"]["counts"], m["confusion"]["levels"]))
    return out


def _confusion(counts: list[list[int]], levels: Sequence[float]) -> Fig:
    fig, (ax,) = _figure(size=(4.2, 3.6))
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


@_styled
def compare_figures(data: list[dict[str, Any]]) -> list[Fig]:
    """Figures that overlay several runs where the paper does: loss curves of all runs on one
    axes (Fig. 7), and scatter and residuals side by side with shared axes (Figs. 8 and 9)."""
    out: list[Fig] = []
    with_ep = [(run_label(d), d["epochs"], PALETTE[i % len(PALETTE)]) for i, d in enumerate(data) if d["epochs"]]
    if with_ep:
        fig, (ax,) = _figure(size=(6.0, 3.6))
        _loss_axes(ax, with_ep)
        out.append(Fig("loss", "Loss curves (Fig. 7)", "Huber loss per epoch of every run: training solid, validation "
                       "dashed (log scale).", fig))
    with_p = [(i, d) for i, d in enumerate(data) if d["predictions"] is not None]
    for name, title, what in (("scatter", "True vs predicted (Fig. 8)", "Predicted against true angular velocity"),
                              ("residuals", "Residuals (Fig. 9)", "Residuals (true − predicted) against true angular velocity")):
        if not with_p:
            break
        fig, axes = _figure(ncols=len(with_p), size=(3.6, 3.4), sharex=True, sharey=True)
        for ax, (i, d) in zip(axes, with_p):
            p = d["predictions"]
            _points(ax, np.asarray(p["y_true"], np.float64), np.asarray(p["pred_both"], np.float64), name,
                    PALETTE[i % len(PALETTE)], seed=i)
            ax.set_title(run_label(d))
        out.append(Fig(name, title, f"{what} on each run's test split, side by side with shared axes. {JITTER_NOTE}", fig))
    return out


def parse_formats(text: str) -> tuple[str, ...]:
    """``"pdf,png"`` -> ("pdf", "png"); raises ValueError naming the allowed formats."""
    fmts = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",") if f.strip()))
    bad = [f for f in fmts if f not in FORMATS]
    if bad or not fmts:
        raise ValueError(f"unknown figure format {', '.join(bad) or '(none)'}; use a comma list of {', '.join(FORMATS)}")
    return fmts


def encode(fig: Fig, fmt: str) -> bytes:
    """The figure as bytes in ``fmt`` (svg, pdf, or png at 300 dpi), without timestamps."""
    import matplotlib

    buf = io.BytesIO()
    meta = {"Date": None} if fmt in ("svg", "pdf") else {}
    with matplotlib.rc_context(STYLE):
        fig.figure.savefig(buf, format=fmt, dpi=DPI, metadata=meta)
    return buf.getvalue()


def save(figs: Iterable[Fig], out_dir: Path, formats: Sequence[str] = FORMATS) -> list[Path]:
    """Write every figure in every format to ``out_dir/<name>.<fmt>``; return the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in figs:
        for fmt in formats:
            path = out_dir / f"{f.name}.{fmt}"
            path.write_bytes(encode(f, fmt))
            paths.append(path)
    return paths


def zip_files(paths: Iterable[Path], prefix: str) -> bytes:
    """A zip of the given figure files under the folder ``prefix/`` (what "download figures" serves)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(paths):
            z.write(p, f"{prefix}/{p.name}")
    return buf.getvalue()
