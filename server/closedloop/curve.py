"""The DAgger curve: collisions per 100 m with 95 % intervals per iteration, against the expert.

The figure is :func:`server.closedloop.figures.curve_figure` (matplotlib): one point per
iteration with its exact Poisson interval as an error bar, and the expert's rate and interval on
the same suite as a green line and band. :func:`curve_svg` gives it as SVG text (the run page's
image); :func:`write_curve_report` writes the chain's self-contained page with the curve
inlined, and the curve as SVG, PDF and 300 dpi PNG beside it in ``figures/``.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from server.closedloop.figures import curve_figure, finite
from server.closedloop.intervals import METHODS, differ
from server.plots import encode, figure_html, write_figures

def curve_svg(points: list[dict[str, Any]], expert: dict[str, Any] | None, key: str = "collisions_per_100m",
              label: str = "collisions per 100 m") -> str:
    """The curve (:func:`server.closedloop.figures.curve_figure`) as an SVG document's text."""
    return encode(curve_figure(points, expert, key, label), "svg").decode("utf-8")


def _cell(v: dict[str, Any] | None, scale: float = 1.0) -> str:
    if not v or not finite(v.get("value")):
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
    fig = curve_figure(points, ex)
    write_figures([fig], path.parent / "figures")
    body = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>steerlab DAgger {html.escape(state['id'])}</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;color:#222}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}figure svg{{max-width:100%;height:auto}}
figcaption{{color:#444;font-size:.9em;max-width:46em}}</style></head><body>
<h1>DAgger {html.escape(state['id'])} ({html.escape(state.get('status', ''))})</h1>
<p>From run <b>{html.escape(c['from_run'])}</b>, {c['iterations']} iteration(s) of {c['rollouts']} roll-out(s) of {c['seconds']:g} s in
training worlds ({html.escape(', '.join(c['worlds'] or state['suite']['worlds']))}, seeds below the suite's), {html.escape(state['beta_schedule'])};
labels: the expert's action for every frame; each iteration retrains {c['epochs']} epoch(s) warm-started from the previous one
on all data so far. Measured on suite <b>{html.escape(state['suite']['tag'])}</b> ({html.escape(state['suite']['description'])}).
Intervals: {html.escape(METHODS['rate'])} for rates, {html.escape(METHODS['share'])} for the share; "differs" = the intervals do not overlap.</p>
<p>Expert on the same episodes: {_cell(ex.get('collisions_per_100m'))} collisions per 100 m over {ex.get('distance_m', 0):.1f} m.</p>
{figure_html([fig])}
<p><a href="figures/dagger-curve.pdf">PDF</a>, <a href="figures/dagger-curve.png">PNG (300 dpi)</a>,
<a href="figures/dagger-curve.svg">SVG</a> of the curve.</p>
<table><tr><th>iteration</th><th>run</th><th>&beta;</th><th>dataset</th><th>new sessions</th><th>distance (m)</th>
<th>collisions / 100 m</th><th>interventions / 100 m</th><th>collision-free episodes (%)</th><th>differs from expert</th></tr>
{''.join(rows)}</table></body></html>"""
    path.write_text(body, encoding="utf-8")
