"""The DAgger curve: collisions per 100 m with 95 % intervals per iteration, against the expert.

:func:`curve_svg` draws it (inline SVG, no dependencies): one point per iteration with its
exact Poisson interval as an error bar, and the expert's rate and interval on the same suite
as a green line and band. :func:`write_curve_report` writes the chain's self-contained page.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

from server.closedloop.intervals import METHODS, differ

W, H, PAD_L, PAD_B, PAD_T, PAD_R = 520, 260, 56, 40, 16, 16


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def curve_svg(points: list[dict[str, Any]], expert: dict[str, Any] | None, key: str = "collisions_per_100m",
              label: str = "collisions per 100 m") -> str:
    """SVG of ``points[i][key]`` ({value, lo, hi}) per iteration, with the expert's band."""
    vals = [p[key] for p in points if p.get(key)]
    tops = [v["hi"] for v in vals if _finite(v.get("hi"))] + [v["value"] for v in vals if _finite(v.get("value"))]
    ex = (expert or {}).get(key)
    if ex and _finite(ex.get("hi")):
        tops.append(ex["hi"])
    ymax = max(tops + [1.0]) * 1.1
    n = max(len(points), 2)
    pw, ph = W - PAD_L - PAD_R, H - PAD_T - PAD_B

    def x_of(i: int) -> float:
        return PAD_L + pw * (i + 0.5) / n

    def y_of(v: float) -> float:
        return PAD_T + ph * (1 - v / ymax)

    parts = [(f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" role="img" '
              f'class="dagger-curve"><title>{html.escape(label)} per DAgger iteration, 95% intervals</title>'),
             f'<rect x="0" y="0" width="{W}" height="{H}" fill="#fff"/>']
    for k in range(5):
        v = ymax * k / 4
        parts.append(f'<line x1="{PAD_L}" x2="{W - PAD_R}" y1="{y_of(v):.1f}" y2="{y_of(v):.1f}" stroke="#eee"/>'
                     f'<text x="{PAD_L - 6}" y="{y_of(v) + 4:.1f}" font-size="10" text-anchor="end">{v:.1f}</text>')
    if ex and _finite(ex.get("value")):
        parts.append(f'<rect x="{PAD_L}" width="{pw}" y="{y_of(ex["hi"]):.1f}" height="{max(1.0, y_of(ex["lo"]) - y_of(ex["hi"])):.1f}" '
                     f'fill="#2ca02c" fill-opacity="0.15"><title>expert 95% interval</title></rect>'
                     f'<line x1="{PAD_L}" x2="{W - PAD_R}" y1="{y_of(ex["value"]):.1f}" y2="{y_of(ex["value"]):.1f}" '
                     f'stroke="#2ca02c" stroke-width="2"><title>expert: {ex["value"]:.2f}</title></line>')
    prev = None
    for i, p in enumerate(points):
        v = p.get(key) or {}
        if not _finite(v.get("value")):
            continue
        x = x_of(i)
        parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{y_of(v["lo"]):.1f}" y2="{y_of(v["hi"]):.1f}" stroke="#1f77b4" stroke-width="1.5"/>')
        if prev is not None:
            parts.append(f'<line x1="{prev[0]:.1f}" y1="{prev[1]:.1f}" x2="{x:.1f}" y2="{y_of(v["value"]):.1f}" stroke="#1f77b4"/>')
        parts.append(f'<circle cx="{x:.1f}" cy="{y_of(v["value"]):.1f}" r="4" fill="#1f77b4"><title>iteration {p["iteration"]}: '
                     f'{v["value"]:.2f} [{v["lo"]:.2f}, {v["hi"]:.2f}]</title></circle>'
                     f'<text x="{x:.1f}" y="{H - PAD_B + 14}" font-size="10" text-anchor="middle">{p["iteration"]}</text>')
        prev = (x, y_of(v["value"]))
    parts.append(f'<text x="{PAD_L + pw / 2}" y="{H - 6}" font-size="11" text-anchor="middle">DAgger iteration (0 = start)</text>'
                 f'<text x="12" y="{PAD_T + ph / 2}" font-size="11" text-anchor="middle" transform="rotate(-90 12 {PAD_T + ph / 2})">'
                 f'{html.escape(label)}</text><line x1="{PAD_L}" y1="{H - PAD_B}" x2="{W - PAD_R}" y2="{H - PAD_B}" stroke="#333"/></svg>')
    return "".join(parts)


def _cell(v: dict[str, Any] | None, scale: float = 1.0) -> str:
    if not v or not _finite(v.get("value")):
        return "n/a"
    return f"{scale * v['value']:.2f} [{scale * v['lo']:.2f}, {scale * v['hi']:.2f}]"


def write_curve_report(state: dict[str, Any], path: Path) -> None:
    """The chain's HTML page: settings, the curve, and a row per iteration with its lineage."""
    ex = state.get("expert") or {}
    points = [it["point"] for it in state["iterations"]]
    rows = []
    for it in state["iterations"]:
        p = it["point"]
        d = differ(p["collisions_per_100m"], ex["collisions_per_100m"]) if ex else False
        beta = "" if it["beta"] is None else f"{it['beta']:.3f}"
        rows.append(f"<tr><td>{it['iteration']}</td><td>{html.escape(it['run'])}</td><td>{beta}</td>"
                    f"<td>{html.escape(str(it.get('dataset') or ''))}</td><td>{len(it.get('sessions') or [])}</td>"
                    f"<td>{p['distance_m']:.1f}</td><td>{_cell(p['collisions_per_100m'])}</td>"
                    f"<td>{_cell(p['interventions_per_100m'])}</td><td>{_cell(p['collision_free_share'], 100)}</td>"
                    f"<td>{'yes' if d else 'no'}</td></tr>")
    c = state["config"]
    body = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>steerlab DAgger {html.escape(state['id'])}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;color:#222}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}</style></head><body>
<h1>DAgger {html.escape(state['id'])} ({html.escape(state.get('status', ''))})</h1>
<p>From run <b>{html.escape(c['from_run'])}</b>, {c['iterations']} iteration(s) of {c['rollouts']} roll-out(s) of {c['seconds']:g} s in
training worlds ({html.escape(', '.join(c['worlds'] or state['suite']['worlds']))}, seeds below the suite's), {html.escape(state['beta_schedule'])};
labels: the expert's action for every frame; each iteration retrains {c['epochs']} epoch(s) warm-started from the previous one
on all data so far. Measured on suite <b>{html.escape(state['suite']['tag'])}</b> ({html.escape(state['suite']['description'])}).
Intervals: {html.escape(METHODS['rate'])} for rates, {html.escape(METHODS['share'])} for the share; "differs" = the intervals do not overlap.</p>
<p>Expert on the same episodes: {_cell(ex.get('collisions_per_100m'))} collisions per 100 m over {ex.get('distance_m', 0):.1f} m.</p>
{curve_svg(points, ex)}
<table><tr><th>iteration</th><th>run</th><th>&beta;</th><th>dataset</th><th>new sessions</th><th>distance (m)</th>
<th>collisions / 100 m</th><th>interventions / 100 m</th><th>collision-free episodes (%)</th><th>differs from expert</th></tr>
{''.join(rows)}</table></body></html>"""
    path.write_text(body, encoding="utf-8")
