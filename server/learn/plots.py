"""Small self-contained SVG plots for reports: line charts, scatter plots, a confusion heatmap.

Each function returns an ``<svg>`` string with no external references, so the HTML report can
inline it and stay a single file. No matplotlib (not installed, and not needed for these).
"""

from __future__ import annotations

import math
from html import escape
from typing import Sequence

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
W, H = 640, 360
M_L, M_R, M_T, M_B = 64, 16, 36, 48


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return [0.0]
    if hi <= lo:
        hi = lo + (abs(lo) or 1.0)
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=10 * mag)
    start = math.floor(lo / step) * step
    ticks, t = [start], start
    while t < hi - step * 1e-9:  # the last tick is the first one at or above hi
        t += step
        ticks.append(round(t, 12))
    return ticks


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-3:
        return f"{v:.1e}"
    return f"{v:.4g}"


class _Axes:
    """Maps data to pixels and draws the frame, ticks, labels and title."""

    def __init__(self, xs: Sequence[float], ys: Sequence[float], title: str, xlabel: str, ylabel: str,
                 square: bool = False) -> None:
        xs = [x for x in xs if math.isfinite(x)] or [0.0, 1.0]
        ys = [y for y in ys if math.isfinite(y)] or [0.0, 1.0]
        x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
        if square:
            x0 = y0 = min(x0, y0)
            x1 = y1 = max(x1, y1)
        self.xt, self.yt = nice_ticks(x0, x1), nice_ticks(y0, y1)
        self.x0, self.x1 = self.xt[0], max(self.xt[-1], self.xt[0] + 1e-12)
        self.y0, self.y1 = self.yt[0], max(self.yt[-1], self.yt[0] + 1e-12)
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel

    def px(self, x: float) -> float:
        return M_L + (x - self.x0) / (self.x1 - self.x0) * (W - M_L - M_R)

    def py(self, y: float) -> float:
        return H - M_B - (y - self.y0) / (self.y1 - self.y0) * (H - M_T - M_B)

    def frame(self) -> list[str]:
        out = [f'<rect x="{M_L}" y="{M_T}" width="{W - M_L - M_R}" height="{H - M_T - M_B}" fill="none" stroke="#888"/>']
        for t in self.xt:
            x = self.px(t)
            out.append(f'<line x1="{x:.1f}" y1="{M_T}" x2="{x:.1f}" y2="{H - M_B}" stroke="#eee"/>')
            out.append(f'<text x="{x:.1f}" y="{H - M_B + 16}" text-anchor="middle">{_fmt(t)}</text>')
        for t in self.yt:
            y = self.py(t)
            out.append(f'<line x1="{M_L}" y1="{y:.1f}" x2="{W - M_R}" y2="{y:.1f}" stroke="#eee"/>')
            out.append(f'<text x="{M_L - 6}" y="{y + 4:.1f}" text-anchor="end">{_fmt(t)}</text>')
        out.append(f'<text x="{W / 2}" y="20" text-anchor="middle" font-weight="bold">{escape(self.title)}</text>')
        out.append(f'<text x="{(M_L + W - M_R) / 2}" y="{H - 10}" text-anchor="middle">{escape(self.xlabel)}</text>')
        out.append(f'<text transform="translate(16,{(M_T + H - M_B) / 2}) rotate(-90)" text-anchor="middle">{escape(self.ylabel)}</text>')
        return out


def _svg(body: list[str]) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {H}" width="{W}" height="{H}" '
            f'font-family="sans-serif" font-size="11">' + "".join(body) + "</svg>")


def _legend(names: list[tuple[str, str, str]]) -> list[str]:
    out = []
    for i, (name, color, dash) in enumerate(names):
        y = M_T + 12 + 16 * i
        out.append(f'<line x1="{W - M_R - 150}" y1="{y - 4}" x2="{W - M_R - 126}" y2="{y - 4}" stroke="{color}" stroke-width="2" stroke-dasharray="{dash}"/>')
        out.append(f'<text x="{W - M_R - 120}" y="{y}">{escape(name)}</text>')
    return out


def line_chart(series: list[dict], title: str, xlabel: str, ylabel: str) -> str:
    """series: [{"name", "x": [...], "y": [...], "dash": bool?, "color": str?}] -> SVG."""
    xs = [x for s in series for x in s["x"]]
    ys = [y for s in series for y in s["y"] if y is not None]
    ax = _Axes(xs, ys, title, xlabel, ylabel)
    body = ax.frame()
    legend = []
    for i, s in enumerate(series):
        color = s.get("color") or PALETTE[i % len(PALETTE)]
        dash = "6 4" if s.get("dash") else ""
        pts = " ".join(f"{ax.px(x):.1f},{ax.py(y):.1f}" for x, y in zip(s["x"], s["y"]) if y is not None and math.isfinite(y))
        if pts:
            body.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.6" stroke-dasharray="{dash}" points="{pts}"/>')
        legend.append((s["name"], color, dash))
    return _svg(body + _legend(legend))


def scatter(x: Sequence[float], y: Sequence[float], title: str, xlabel: str, ylabel: str, identity: bool = False,
            zero_line: bool = False, color: str = PALETTE[0]) -> str:
    """Points (with an optional y = x identity line or a y = 0 line) -> SVG."""
    ax = _Axes(list(x), list(y), title, xlabel, ylabel, square=identity)
    body = ax.frame()
    if identity:
        lo, hi = max(ax.x0, ax.y0), min(ax.x1, ax.y1)
        body.append(f'<line x1="{ax.px(lo):.1f}" y1="{ax.py(lo):.1f}" x2="{ax.px(hi):.1f}" y2="{ax.py(hi):.1f}" stroke="#444" stroke-dasharray="4 3"/>')
    if zero_line and ax.y0 <= 0 <= ax.y1:
        body.append(f'<line x1="{M_L}" y1="{ax.py(0):.1f}" x2="{W - M_R}" y2="{ax.py(0):.1f}" stroke="#444" stroke-dasharray="4 3"/>')
    body += [f'<circle cx="{ax.px(a):.1f}" cy="{ax.py(b):.1f}" r="3" fill="{color}" fill-opacity="0.6"/>'
             for a, b in zip(x, y) if math.isfinite(a) and math.isfinite(b)]
    return _svg(body)


def heatmap(counts: list[list[int]], labels: Sequence[float], title: str, xlabel: str = "predicted level",
            ylabel: str = "true level") -> str:
    """A confusion matrix as coloured cells with their counts -> SVG."""
    k = len(labels)
    size = min(W - M_L - M_R, H - M_T - M_B) / max(k, 1)
    top = max((c for row in counts for c in row), default=0) or 1
    body = [f'<text x="{W / 2}" y="20" text-anchor="middle" font-weight="bold">{escape(title)}</text>']
    for i in range(k):
        for j in range(k):
            c = counts[i][j]
            shade = int(255 - 200 * c / top)
            x, y = M_L + j * size, M_T + i * size
            body.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{size:.1f}" height="{size:.1f}" fill="rgb({shade},{shade},255)" stroke="#fff"/>')
            body.append(f'<text x="{x + size / 2:.1f}" y="{y + size / 2 + 4:.1f}" text-anchor="middle">{c}</text>')
        body.append(f'<text x="{M_L - 6}" y="{M_T + i * size + size / 2 + 4:.1f}" text-anchor="end">{labels[i]:+.1f}</text>')
        body.append(f'<text x="{M_L + i * size + size / 2:.1f}" y="{M_T + k * size + 14:.1f}" text-anchor="middle">{labels[i]:+.1f}</text>')
    body.append(f'<text x="{M_L + k * size / 2:.1f}" y="{M_T + k * size + 32:.1f}" text-anchor="middle">{escape(xlabel)}</text>')
    body.append(f'<text transform="translate(16,{M_T + k * size / 2:.1f}) rotate(-90)" text-anchor="middle">{escape(ylabel)}</text>')
    return _svg(body)
