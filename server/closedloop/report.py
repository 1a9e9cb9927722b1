"""The closed-loop report: one self-contained HTML page comparing models, with inline SVG.

A table of the headline figures per model (and the expert on the same episodes), a bar chart of
the share of driving time at each steering level, and per episode a top-down plot: the
world's walls and obstacles as outlines, the path (blue while the driver under test drives,
orange while the safety operator has taken over) and a red cross at each collision.
"""

from __future__ import annotations

import html
import math
from typing import Any

from robot_agent.sim.presets import make_layout
from server.closedloop.episodes import EpisodeResult
from server.closedloop.metrics import LEVEL_KEYS

PLOT_PX = 300
COLORS = {"model": "#1f77b4", "expert": "#2ca02c", "safety": "#ff7f0e", "mix": "#9467bd"}


def _fmt(v: Any, digits: int = 2) -> str:
    if isinstance(v, dict) and "lo" in v:
        scale = 100.0 if "n" in v else 1.0  # shares in percent
        unit = " %" if "n" in v else ""
        if any(isinstance(v[k], float) and math.isnan(v[k]) for k in ("value", "lo", "hi")):
            return "n/a"
        return f"{scale * v['value']:.{digits}f}{unit} [{scale * v['lo']:.{digits}f}, {scale * v['hi']:.{digits}f}]"
    if isinstance(v, dict) and "value" in v:
        return ("&ge; " if v["lower_bound"] else "") + _fmt(v["value"], digits)
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.{digits}f}"
    return html.escape(str(v))


def trajectory_svg(ep: EpisodeResult, title: str = "") -> str:
    """Top-down plot of one episode in world metres (y up)."""
    layout = make_layout(ep.preset, ep.seed)
    x0, x1, y0, y1 = layout.bounds
    pad = 0.3
    w, h = x1 - x0 + 2 * pad, y1 - y0 + 2 * pad
    scale = PLOT_PX / max(w, h)

    def px(x: float, y: float) -> str:
        return f"{(x - x0 + pad) * scale:.1f},{(y1 + pad - y) * scale:.1f}"

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w * scale:.0f}" height="{h * scale:.0f}" '
             f'viewBox="0 0 {w * scale:.0f} {h * scale:.0f}" role="img"><title>{html.escape(title)}</title>',
             f'<rect x="0" y="0" width="{w * scale:.0f}" height="{h * scale:.0f}" fill="#fafafa"/>']
    for s in layout.shapes:
        fill = "#bbb" if s.wall else "#ddd"
        if s.kind == "box":
            hx, hy = s.size[0], s.size[1]
            c, si = math.cos(s.yaw), math.sin(s.yaw)
            corners = [(s.x + c * a - si * b, s.y + si * a + c * b) for a, b in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            parts.append(f'<polygon points="{" ".join(px(*p) for p in corners)}" fill="{fill}" stroke="#555" stroke-width="1"/>')
        else:
            cx, cy = px(s.x, s.y).split(",")
            parts.append(f'<circle cx="{cx}" cy="{cy}" r="{s.size[0] * scale:.1f}" fill="{fill}" stroke="#555" stroke-width="1"/>')
    # The path as runs of the same driver, so take-overs show in their own colour.
    run: list[str] = []
    driver = None
    for t in ep.ticks:
        if t.driver != driver and run:
            parts.append(_polyline(run, COLORS.get(driver or "", "#000")))
            run = run[-1:]
        driver = t.driver
        run.append(px(t.x, t.y))
    if run:
        parts.append(_polyline(run, COLORS.get(driver or "", "#000")))
    if ep.ticks:
        sx, sy = px(ep.ticks[0].x, ep.ticks[0].y).split(",")
        parts.append(f'<circle cx="{sx}" cy="{sy}" r="4" fill="none" stroke="#000" stroke-width="1.5"><title>start</title></circle>')
    prev = ep.ticks[0].collisions if ep.ticks else 0
    for t in ep.ticks:
        if t.collisions > prev:
            cx, cy = (float(v) for v in px(t.x, t.y).split(","))
            parts.append(f'<path d="M{cx - 5:.1f},{cy - 5:.1f}L{cx + 5:.1f},{cy + 5:.1f}M{cx - 5:.1f},{cy + 5:.1f}L{cx + 5:.1f},{cy - 5:.1f}" '
                         f'stroke="#d62728" stroke-width="2.5"><title>collision at {t.t:.1f} s</title></path>')
        prev = t.collisions
    parts.append("</svg>")
    return "".join(parts)


def _polyline(points: list[str], color: str) -> str:
    return f'<polyline points="{" ".join(points)}" fill="none" stroke="{color}" stroke-width="2" stroke-linejoin="round"/>'


def levels_svg(shares: dict[str, dict[str, float]]) -> str:
    """Grouped bars: share of driving time at each steering level, one colour per model."""
    names = list(shares)
    bw, gap, hpx = 10, 14, 120
    group = bw * max(len(names), 1) + gap
    width = 40 + group * len(LEVEL_KEYS)
    palette = ["#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{hpx + 40}" role="img">'
             f'<title>share of driving time per steering level</title>']
    for gi, key in enumerate(LEVEL_KEYS):
        gx = 40 + gi * group
        parts.append(f'<text x="{gx + group / 2 - gap / 2:.0f}" y="{hpx + 15}" font-size="10" text-anchor="middle">{key}</text>')
        for ni, name in enumerate(names):
            v = shares[name].get(key, 0.0)
            bh = v * hpx
            parts.append(f'<rect x="{gx + ni * bw}" y="{hpx - bh:.1f}" width="{bw - 1}" height="{bh:.1f}" '
                         f'fill="{palette[ni % len(palette)]}"><title>{html.escape(name)} {key} rad/s: {100 * v:.1f}%</title></rect>')
    for ni, name in enumerate(names):
        parts.append(f'<rect x="{40 + ni * 120}" y="{hpx + 24}" width="10" height="10" fill="{palette[ni % len(palette)]}"/>'
                     f'<text x="{54 + ni * 120}" y="{hpx + 33}" font-size="10">{html.escape(name)}</text>')
    parts.append(f'<line x1="38" y1="{hpx}" x2="{width}" y2="{hpx}" stroke="#333"/>'
                 f'<text x="2" y="10" font-size="10">100%</text><text x="2" y="{hpx}" font-size="10">0</text></svg>')
    return "".join(parts)


ROWS = [
    ("episodes", "episodes", 0),
    ("driving_distance_m", "distance driven (m)", 1),
    ("collisions", "collisions", 0),
    ("collisions_per_100m_ci", "collisions per 100 m [95% CI]", 1),
    ("interventions_per_100m_ci", "interventions per 100 m [95% CI]", 1),
    ("collision_free_share_ci", "collision-free episodes [95% CI]", 0),
    ("mean_distance_between_collisions_m", "mean distance between collisions (m)", 1),
    ("interventions", "interventions", 0),
    ("mean_distance_between_interventions_m", "mean distance between interventions (m)", 1),
    ("time_stuck_s", "time stuck (s)", 1),
    ("takeover_s", "time under take-over (s)", 1),
    ("speedup", "sim speed (x real time)", 1),
]


def render_report(summary: dict[str, Any], episodes: dict[str, list[EpisodeResult]]) -> str:
    """The HTML page for a :func:`server.closedloop.runner.run_closed_loop` summary."""
    names = list(summary["drivers"])
    head = "".join(f"<th>{html.escape(n)}</th>" for n in names)
    body = []
    for key, label, digits in ROWS:
        cells = "".join(f"<td>{_fmt(summary['drivers'][n]['aggregate'].get(key), digits)}</td>" for n in names)
        body.append(f"<tr><th>{label}</th>{cells}</tr>")
    shares = {n: summary["drivers"][n]["aggregate"]["level_share"] for n in names}
    s = summary["settings"]
    suite = summary.get("suite") or {}
    methods = summary.get("intervals") or {}
    verdicts = []
    for n, flags in (summary.get("differ_from_expert") or {}).items():
        said = [k.replace("_ci", "").replace("_", " ") for k, v in flags.items() if v]
        verdicts.append(f"<li>{html.escape(n)} differs from the expert on: {html.escape(', '.join(said))}</li>" if said else
                        f"<li>{html.escape(n)}: the suite cannot tell it from the expert (all intervals overlap)</li>")
    suite_p = (f"<p>Suite <b>{html.escape(suite.get('tag', ''))}</b>: {html.escape(suite.get('description', ''))}. "
               f"Intervals: rates by {html.escape(methods.get('rate', ''))}, the collision-free share by "
               f"{html.escape(methods.get('share', ''))}; two drivers differ only where their intervals do not overlap. "
               f"Wall time {summary.get('wall_s', 0):g} s with {s.get('workers', 1)} process(es).</p>"
               f"<ul>{''.join(verdicts)}</ul>") if suite else ""
    sections = []
    for n in names:
        plots = []
        for ep, m in zip(episodes.get(n, []), summary["drivers"][n]["episodes"]):
            cap = (f"{ep.preset} seed {ep.seed}: {m['driving_distance_m']:.1f} m, {m['driving_collisions']} collisions, "
                   f"{m['interventions']} interventions" + (f", session {ep.session_id}" if ep.session_id else ""))
            plots.append(f"<figure>{trajectory_svg(ep, cap)}<figcaption>{html.escape(cap)}</figcaption></figure>")
        sections.append(f"<h2>{html.escape(n)}</h2><div class='grid'>{''.join(plots)}</div>")
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>steerlab closed-loop evaluation</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;color:#222}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}th:first-child{{text-align:left}}
.grid{{display:flex;flex-wrap:wrap;gap:12px}}figure{{margin:0}}figcaption{{font-size:12px;max-width:300px}}
.legend span{{display:inline-block;width:12px;height:4px;margin:0 4px 2px 12px}}</style></head><body>
<h1>Closed-loop evaluation</h1>
<p>{s['episodes']} episodes of {s['seconds']:g} s sim time per driver in {html.escape(', '.join(s['worlds']))}, seeds from
{s['seed0']} (held out from training), autopilot latency {s['delay_ticks']} tick(s) at {s['rate_hz']:g} Hz; after a collision or 1 s stuck the safety
operator turns in place until clear, drives {s['takeover_s']:g} s, and hands back. Definitions: docs/deploy.md.</p>
{suite_p}
<table><tr><th></th>{head}</tr>{''.join(body)}</table>
<h2>Steering levels (share of driving time)</h2>{levels_svg(shares)}
<p class="legend">Paths:<span style="background:{COLORS['model']}"></span>model<span style="background:{COLORS['expert']}"></span>expert
<span style="background:{COLORS['safety']}"></span>safety operator (take-over); red cross: collision.</p>
{''.join(sections)}</body></html>"""


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The headline figures as text lines (the CLI prints them): rates with intervals, verdicts."""
    suite = summary.get("suite") or {}
    lines = [f"suite {suite.get('tag', '?')}: {suite.get('description', '')}; wall {summary.get('wall_s', 0):g} s"]
    for name, d in summary["drivers"].items():
        a = d["aggregate"]
        lines.append(f"{name:<28} {a['driving_distance_m']:7.1f} m  collisions/100m {_txt(a['collisions_per_100m_ci'])}  "
                     f"interventions/100m {_txt(a['interventions_per_100m_ci'])}  collision-free {_txt(a['collision_free_share_ci'])}")
    for name, flags in (summary.get("differ_from_expert") or {}).items():
        said = [k.replace("_ci", "") for k, v in flags.items() if v]
        lines.append(f"{name}: " + (f"differs from the expert on {', '.join(said)}" if said else "indistinguishable from the expert"))
    methods = summary.get("intervals") or {}
    lines.append(f"intervals: rates {methods.get('rate', '')}; share {methods.get('share', '')}")
    return lines


def _txt(v: dict[str, Any]) -> str:
    return html.unescape(_fmt(v, 1))
