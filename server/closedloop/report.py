"""The closed-loop report: one self-contained HTML page comparing models, its figures inlined as SVG.

A table of the headline figures per model (and the expert on the same episodes) with their
intervals and verdicts, then the figures of :mod:`server.closedloop.figures` (matplotlib): the
share of driving time at each steering level, and per episode a top-down plot with every
driver's run side by side. :func:`write_report` also saves the figures as SVG, PDF and 300 dpi
PNG in ``figures/`` and zips them as ``figures.zip``, which the page links to.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

from server.closedloop.episodes import EpisodeResult
from server.closedloop.figures import closedloop_figures
from server.closedloop.results import FIGURES_DIR, FIGURES_ZIP
from server.plots import Fig, figure_html, write_figures, zip_files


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


def write_report(out_dir: Path, summary: dict[str, Any], episodes: dict[str, list[EpisodeResult]]) -> Path:
    """Write ``report.html``, ``figures/*.{svg,pdf,png}`` (with ``figures.json``) and ``figures.zip``
    into ``out_dir``; return the report's path."""
    figs = closedloop_figures(summary, episodes)
    files = write_figures(figs, out_dir / FIGURES_DIR)
    (out_dir / FIGURES_ZIP).write_bytes(zip_files(files, f"{out_dir.name}-figures"))
    path = out_dir / "report.html"
    path.write_text(render_report(summary, figs), encoding="utf-8")
    return path


def render_report(summary: dict[str, Any], figs: list[Fig]) -> str:
    """The HTML page for a :func:`server.closedloop.runner.run_closed_loop` summary and its figures."""
    names = list(summary["drivers"])
    head = "".join(f"<th>{html.escape(n)}</th>" for n in names)
    body = []
    for key, label, digits in ROWS:
        cells = "".join(f"<td>{_fmt(summary['drivers'][n]['aggregate'].get(key), digits)}</td>" for n in names)
        body.append(f"<tr><th>{label}</th>{cells}</tr>")
    worlds = list(dict.fromkeys(w for n in names for w in summary["drivers"][n].get("by_world", {})))
    by_world = [f"<tr><th>{html.escape(w)}</th>" + "".join(
        f"<td>{_world_cell(summary['drivers'][n].get('by_world', {}).get(w))}</td>" for n in names) + "</tr>" for w in worlds]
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
               f"Wall time {summary.get('wall_s', 0):g} s with {s.get('workers', 1)} process(es)"
               f"{_resumed(summary)}.</p>"
               f"<ul>{''.join(verdicts)}</ul>") if suite else ""
    by_episode = [f for f in figs if f.name.startswith("episode-")]
    others = [f for f in figs if not f.name.startswith("episode-")]
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>steerlab closed-loop evaluation</title>
<style>body{{font-family:system-ui,sans-serif;margin:2em;color:#222;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}th:first-child{{text-align:left}}
figure{{margin:1.5em 0}}figure svg{{max-width:100%;height:auto}}figcaption{{color:#444;font-size:.9em;max-width:60em}}</style></head><body>
<h1>Closed-loop evaluation</h1>
<p>{s['episodes']} episodes of {s['seconds']:g} s sim time per driver in {html.escape(', '.join(s['worlds']))}, seeds from
{s['seed0']} (held out from training), autopilot latency {s['delay_ticks']} tick(s) at {s['rate_hz']:g} Hz; after a collision or 1 s stuck the safety
operator turns in place until clear, drives {s['takeover_s']:g} s, and hands back. Definitions: docs/deploy.md.</p>
{suite_p}
<table><tr><th></th>{head}</tr>{''.join(body)}</table>
{(f"<h2>By world kind</h2><p>Collisions per 100 m [95% CI] (collisions in distance driven); collision-free episodes.</p>"
  f"<table><tr><th>world</th>{head}</tr>{''.join(by_world)}</table>") if len(worlds) > 1 else ""}
{_contacts_p(summary)}
<p><a href="{FIGURES_ZIP}" download>Download the figures</a> (SVG, PDF and 300 dpi PNG, {len(figs)} figures).</p>
{figure_html(others)}
<h2>Episodes</h2>
{figure_html(by_episode, heading="h3")}</body></html>"""


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The headline figures as text lines (the CLI prints them): rates with intervals, verdicts."""
    suite = summary.get("suite") or {}
    lines = [f"suite {suite.get('tag', '?')}: {suite.get('description', '')}; wall {summary.get('wall_s', 0):g} s"]
    for name, d in summary["drivers"].items():
        a = d["aggregate"]
        lines.append(f"{name:<28} {a['driving_distance_m']:7.1f} m  collisions/100m {_txt(a['collisions_per_100m_ci'])}  "
                     f"interventions/100m {_txt(a['interventions_per_100m_ci'])}  collision-free {_txt(a['collision_free_share_ci'])}")
    for name, d in summary["drivers"].items():
        worlds = d.get("by_world") or {}
        if len(worlds) > 1:
            lines.append(f"{name:<28} by world, collisions/100m: " + "; ".join(
                f"{w} {_txt(a['collisions_per_100m_ci'])}" for w, a in worlds.items()))
    for name, flags in (summary.get("differ_from_expert") or {}).items():
        said = [k.replace("_ci", "") for k, v in flags.items() if v]
        lines.append(f"{name}: " + (f"differs from the expert on {', '.join(said)}" if said else "indistinguishable from the expert"))
    methods = summary.get("intervals") or {}
    lines.append(f"intervals: rates {methods.get('rate', '')}; share {methods.get('share', '')}")
    return lines


def _contacts_p(summary: dict[str, Any]) -> str:
    """One sentence: per driver, how many of the collisions it drove into no recent frame showed."""
    parts = []
    for n, d in summary["drivers"].items():
        c = d.get("contacts") or {}
        if c.get("contacts"):
            people = f", and {c['people']} with people" if c.get("people") else ""
            parts.append(f"{html.escape(n)}: {c['unseen']} of {c['contacts'] - c.get('people', 0)} with walls and obstacles{people}")
    if not parts:
        return ""
    return ("<p>Collisions whose contact point no frame showed in the last second before the contact (a corner that had "
            "left the view, something beside or behind): " + "; ".join(parts) + ". Bearings in the figure below.</p>")


def _world_cell(a: dict[str, Any] | None) -> str:
    """One world's cell: its collision rate with interval, the counts, the collision-free share."""
    if not a:
        return "–"
    free = a["collision_free_share_ci"]
    return (f"{_fmt(a['collisions_per_100m_ci'], 1)} ({a['collisions']} in {a['driving_distance_m']:.1f} m); "
            f"{round(free['value'] * free['n']) if free.get('n') else 0} of {a['episodes']} free")


def _txt(v: dict[str, Any]) -> str:
    return html.unescape(_fmt(v, 1))


def _resumed(summary: dict[str, Any]) -> str:
    """Said after the wall time when the evaluation resumed: the time is this run's alone, and how
    many episodes it kept from an earlier run that was cut off."""
    n = int(summary.get("resumed_episodes") or 0)
    return f" (this run alone: {n} episode(s) were kept from an earlier run that was cut off)" if n else ""
