"""Paper-ready figures with matplotlib: the light theme, the file formats, inlining and zips.

What every report's figures share (the learning report's in :mod:`server.learn.figures`, the
closed-loop report's and the DAgger curve's in :mod:`server.closedloop.figures`): a figure is
saved as vector SVG and PDF and as a 300 dpi PNG, on a white background, and inlined in an HTML
report as SVG. Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never
through ``pyplot``: no global state, safe in the web process and in threads. matplotlib (the
``train`` extra) is imported when a figure is drawn, so importing this module costs nothing.
"""

from __future__ import annotations

import functools
import io
import json
import zipfile
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence, TypeVar

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

FORMATS = ("svg", "pdf", "png")
DPI = 300
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
STYLE: dict[RcKeyType, Any] = {
    "figure.facecolor": "white", "axes.facecolor": "white", "savefig.facecolor": "white",
    "axes.edgecolor": "#333333", "axes.labelcolor": "#111111", "text.color": "#111111",
    "xtick.color": "#333333", "ytick.color": "#333333", "axes.grid": True, "grid.color": "#dddddd",
    "grid.linewidth": 0.6, "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
    "legend.frameon": False, "svg.fonttype": "none", "svg.hashsalt": "steerlab", "pdf.fonttype": 42,
}

T = TypeVar("T")


@dataclass
class Fig:
    """One figure: file stem, title (as the report heads it), caption, and the matplotlib Figure."""

    name: str
    title: str
    caption: str
    figure: Any
    encoded: dict[str, bytes] = field(default_factory=dict, repr=False, compare=False)
    """Bytes already drawn per format, so the inlined SVG and the saved file are drawn once."""


def new_figure(ncols: int = 1, size: tuple[float, float] = (5.0, 3.2), nrows: int = 1, **subplot_kw: Any) -> tuple[Any, list[Any]]:
    """A light-themed Figure with ``nrows`` x ``ncols`` axes, each ``size`` inches (shared axes
    when asked); the axes come back row by row in one list."""
    import matplotlib
    from matplotlib.figure import Figure

    with matplotlib.rc_context(STYLE):
        fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False, **subplot_kw)
    return fig, [ax for row in axes for ax in row]


def styled(fn: Callable[..., T]) -> Callable[..., T]:
    """Run a drawing function under the light style (rcParams apply when artists are made)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> T:
        import matplotlib

        with matplotlib.rc_context(STYLE):
            return fn(*args, **kwargs)

    return wrapper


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

    if fmt not in fig.encoded:
        buf = io.BytesIO()
        meta = {"Date": None} if fmt in ("svg", "pdf") else {}
        with matplotlib.rc_context(STYLE):
            fig.figure.savefig(buf, format=fmt, dpi=DPI, metadata=meta)
        fig.encoded[fmt] = buf.getvalue()
    return fig.encoded[fmt]


def svg_inline(fig: Fig) -> str:
    """The figure's SVG without its XML prologue, to inline in HTML."""
    text = encode(fig, "svg").decode("utf-8")
    return text[text.index("<svg"):]


def figure_html(figs: Iterable[Fig], heading: str = "h2") -> str:
    """Each figure inlined as SVG, headed by its title, with its caption."""
    return "".join(f"<figure><{heading}>{escape(f.title)}</{heading}>{svg_inline(f)}<figcaption>{escape(f.caption)}</figcaption>"
                   f"</figure>" for f in figs)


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


def write_figures(figs: list[Fig], out_dir: Path, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """Save the figures and a ``figures.json`` manifest (name, title, caption, files) to ``out_dir``,
    after removing the figures an earlier write left there."""
    for old in out_dir.glob("*") if out_dir.is_dir() else ():
        if old.is_file():
            old.unlink()
    paths = save(figs, out_dir, formats)
    manifest = [{"name": f.name, "title": f.title, "caption": f.caption, "files": [f"{f.name}.{x}" for x in formats]} for f in figs]
    (out_dir / "figures.json").write_text(json.dumps(manifest, indent=2))
    return paths


def zip_files(paths: Iterable[Path], prefix: str) -> bytes:
    """A zip of the given figure files under the folder ``prefix/`` (what "download figures" serves)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted(paths):
            z.write(p, f"{prefix}/{p.name}")
    return buf.getvalue()
