"""Closed-loop figures, drawn with matplotlib on the light theme of :mod:`server.plots`.

- per episode, a top-down plot of the world in metres with one panel per driver on shared axes:
  walls and obstacles as outlines, the path coloured by who drove (the driver under test, the
  expert by β-mixing, the safety operator during a take-over), the start, each take-over and
  each collision marked;
- the headline rates per driver (collisions and interventions per 100 m with 95 % exact Poisson
  intervals, the collision-free share of episodes with its Wilson interval) as points with error bars;
- collisions per 100 m per world kind and driver, with the same intervals;
- the share of driving time at each steering level, grouped bars per driver;
- where the collisions touched the chassis: a polar histogram of contact bearings per driver,
  with the camera's field of view shaded (:mod:`server.closedloop.contacts`);
- the DAgger curve: collisions per 100 m per iteration with 95 % exact Poisson intervals as
  error bars, the expert's rate and interval as a line and band.

Each is a :class:`server.plots.Fig`, so the reports inline them as SVG and save them as SVG,
PDF and 300 dpi PNG.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from robot_agent.sim.presets import make_layout
from robot_agent.sim.robot import CAMERA_FOV_DEG
from server.closedloop.episodes import EpisodeResult
from server.closedloop.metrics import LEVEL_KEYS
from server.plots import PALETTE, Fig, new_figure, styled

DRIVER_COLORS = {"model": PALETTE[0], "expert": "#2ca02c", "mix": "#9467bd", "safety": "#ff7f0e"}
DRIVER_LABELS = {"model": "driver under test", "expert": "expert", "mix": "expert (β-mixing)",
                 "safety": "safety operator (take-over)"}
COLLISION = "#d62728"
WALL, OBSTACLE, EDGE = "#9e9e9e", "#d9d9d9", "#555555"
PAD_M = 0.3
PANEL_IN = 3.4


def _outline(ax: Any, preset: str, seed: int) -> tuple[float, float, float, float]:
    """Draw the world's walls and obstacles; return its bounds (x0, x1, y0, y1) in metres."""
    from matplotlib.patches import Circle, Polygon

    layout = make_layout(preset, seed)
    for s in layout.shapes:
        face = WALL if s.wall else OBSTACLE
        if s.kind == "box":
            hx, hy = s.size[0], s.size[1]
            c, si = math.cos(s.yaw), math.sin(s.yaw)
            corners = [(s.x + c * a - si * b, s.y + si * a + c * b) for a, b in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            ax.add_patch(Polygon(corners, closed=True, facecolor=face, edgecolor=EDGE, lw=0.6, zorder=1))
        else:  # cylinders, spheres and capsules seen from above
            ax.add_patch(Circle((s.x, s.y), s.size[0], facecolor=face, edgecolor=EDGE, lw=0.6, zorder=1))
    return layout.bounds


def _path(ax: Any, ep: EpisodeResult) -> tuple[set[str], int, int]:
    """Draw the path in runs of the same driver, the start, take-overs and collisions;
    return the drivers seen, the collisions and the take-overs drawn."""
    kinds: set[str] = set()
    run: list[tuple[float, float]] = []
    driver = None
    for t in ep.ticks:
        if t.driver != driver and run:
            _line(ax, run, driver or "")
            kinds.add(driver or "")
            run = run[-1:]
        driver = t.driver
        run.append((t.x, t.y))
    if run:
        _line(ax, run, driver or "")
        kinds.add(driver or "")
    if not ep.ticks:
        return kinds, 0, 0
    ax.plot([ep.ticks[0].x], [ep.ticks[0].y], "o", ms=6, mfc="none", mec="#111111", mew=1.3, zorder=4)
    takeovers = [(iv["x"], iv["y"]) for iv in ep.interventions]
    hits = [t for prev, t in zip([None, *ep.ticks], ep.ticks) if t.collisions > (prev.collisions if prev else 0)]
    if takeovers:
        ax.plot([x for x, _ in takeovers], [y for _, y in takeovers], "^", ms=6, color=DRIVER_COLORS["safety"], mec="#111111",
                mew=0.6, zorder=5)
    if hits:
        ax.plot([t.x for t in hits], [t.y for t in hits], "x", ms=7, mew=2.0, color=COLLISION, zorder=6)
    return kinds, len(hits), len(takeovers)


def _line(ax: Any, pts: list[tuple[float, float]], driver: str) -> None:
    ax.plot([p[0] for p in pts], [p[1] for p in pts], color=DRIVER_COLORS.get(driver, "#000000"), lw=1.4,
            solid_joinstyle="round", zorder=3)


def _legend(fig: Any, kinds: set[str]) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=DRIVER_COLORS[k], lw=1.6, label=DRIVER_LABELS[k]) for k in DRIVER_COLORS if k in kinds]
    handles += [Line2D([], [], ls="none", marker="o", mfc="none", mec="#111111", label="start"),
                Line2D([], [], ls="none", marker="^", color=DRIVER_COLORS["safety"], mec="#111111", mew=0.6, label="take-over"),
                Line2D([], [], ls="none", marker="x", color=COLLISION, mew=2.0, label="collision")]
    fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 4))


def episode_figure(preset: str, seed: int, runs: Sequence[tuple[str, EpisodeResult, dict[str, Any]]], index: int = 0) -> Fig:
    """One episode (world ``preset``, ``seed``) driven by each of ``runs`` (driver name, result,
    its episode metrics), one panel per driver on shared axes."""
    fig, axes = new_figure(ncols=max(len(runs), 1), size=(PANEL_IN, PANEL_IN + 0.5), sharex=True, sharey=True)
    kinds: set[str] = set()
    for ax, (name, ep, m) in zip(axes, runs):
        x0, x1, y0, y1 = _outline(ax, preset, seed)
        seen, hits, takeovers = _path(ax, ep)
        kinds |= seen
        ax.set_xlim(x0 - PAD_M, x1 + PAD_M)
        ax.set_ylim(y0 - PAD_M, y1 + PAD_M)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_title(f"{name}\n{m['driving_distance_m']:.1f} m, {hits} collision(s), {takeovers} take-over(s)", fontsize=8)
    axes[0].set_ylabel("y (m)")
    _legend(fig, kinds)
    names = ", ".join(n for n, _, _ in runs)
    recorded = "; ".join(f"{n}: {ep.session_id}" for n, ep, _ in runs if ep.session_id)
    return Fig(f"episode-{index:02d}-{preset}-{seed}", f"Episode {index + 1}: {preset}, seed {seed}",
               f"Top-down view of {preset} (seed {seed}) in metres, driven by {names} on the same start: walls dark grey, "
               "obstacles light grey; the path is coloured by who drove; triangles mark the safety operator's take-overs "
               "and red crosses collisions." + (f" Recorded sessions (open them in the viewer): {recorded}." if recorded else ""),
               fig)


def levels_figure(shares: dict[str, dict[str, float]]) -> Fig:
    """Grouped bars: the share of driving time at each steering level, one colour per driver."""
    names = list(shares)
    fig, (ax,) = new_figure(size=(6.0, 3.2))
    width = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        color = driver_color(name, i)
        xs = [k + (i - (len(names) - 1) / 2) * width for k in range(len(LEVEL_KEYS))]
        ax.bar(xs, [100 * shares[name].get(key, 0.0) for key in LEVEL_KEYS], width=width * 0.95, color=color, label=name)
    ax.set_xticks(range(len(LEVEL_KEYS)), [f"{float(k):+.1f}" for k in LEVEL_KEYS])
    ax.set_xlabel("steering level, angular velocity (rad/s)")
    ax.set_ylabel("share of driving time (%)")
    ax.legend(loc="upper right")
    return Fig("steering-levels", "Steering levels (share of driving time)",
               "Share of the time each driver was in control at each steering level (positive = left).", fig)


RATE_PANELS = (("collisions_per_100m_ci", "collisions per 100 m", 1.0),
               ("interventions_per_100m_ci", "interventions per 100 m", 1.0),
               ("collision_free_share_ci", "collision-free episodes (%)", 100.0))


def driver_color(name: str, index: int) -> str:
    """The expert in green, the drivers under test in the palette's other colours, in order."""
    return DRIVER_COLORS["expert"] if name == "expert" else PALETTE[(index if index < 2 else index + 2) % len(PALETTE)]


def rates_figure(aggregates: dict[str, dict[str, Any]]) -> Fig:
    """Per driver, the headline figures with their 95 % intervals as error bars, one panel each
    (collisions per 100 m, interventions per 100 m, collision-free share of episodes)."""
    names = list(aggregates)
    fig, axes = new_figure(ncols=len(RATE_PANELS), size=(2.6, 0.9 + 0.45 * max(len(names), 2)), sharey=True)
    for ax, (key, label, scale) in zip(axes, RATE_PANELS):
        for i, name in enumerate(names):
            v = aggregates[name].get(key) or {}
            if not all(finite(v.get(k)) for k in ("value", "lo", "hi")):
                ax.annotate("n/a", (0, i), xytext=(4, 0), textcoords="offset points", va="center", fontsize=7)
                continue
            x, lo, hi = scale * v["value"], scale * v["lo"], scale * v["hi"]
            ax.errorbar([x], [i], xerr=[[max(x - lo, 0.0)], [max(hi - x, 0.0)]], fmt="o", ms=5, capsize=4, lw=1.4,
                        color=driver_color(name, i))
            ax.annotate(f"{x:.2f}" if scale == 1.0 else f"{x:.0f}", (x, i), xytext=(0, 6), textcoords="offset points",
                        ha="center", fontsize=7, color=driver_color(name, i))
        right = 100.0 if scale != 1.0 else max(ax.get_xlim()[1], 1.0)
        ax.set_xlim(-0.04 * right, 1.04 * right)  # a margin, so points at 0 or 100 % show whole
        ax.set_xlabel(label)
        ax.grid(axis="y", visible=False)
    axes[0].set_yticks(range(len(names)), names)
    axes[0].set_ylim(len(names) - 0.5, -0.5)
    return Fig("rates", "Collisions, interventions and collision-free episodes per driver (95% intervals)",
               "Each driver's rate per 100 m driven (points) with its exact Poisson (Garwood) 95% interval, and the share of "
               "episodes without a collision with its Wilson score 95% interval (error bars); every driver drove the same "
               "episodes. Two drivers differ on a figure only where their intervals do not overlap.", fig)


def worlds_figure(worlds: dict[str, dict[str, dict[str, Any]]]) -> Fig:
    """Collisions per 100 m per world kind (rows) and driver (colours), each with its exact Poisson
    95 % interval: which kinds of world a driver fails in. ``worlds`` is driver -> world -> aggregate."""
    names = list(worlds)
    kinds = list(dict.fromkeys(w for n in names for w in worlds[n]))
    fig, (ax,) = new_figure(size=(5.6, 0.9 + 0.55 * max(len(kinds), 2)))
    step = 0.7 / max(len(names), 1)
    for i, name in enumerate(names):
        color = driver_color(name, i)
        for k, world in enumerate(kinds):
            v = (worlds[name].get(world) or {}).get("collisions_per_100m_ci") or {}
            y = k + (i - (len(names) - 1) / 2) * step
            if not all(finite(v.get(key)) for key in ("value", "lo", "hi")):
                continue
            ax.errorbar([v["value"]], [y], xerr=[[max(v["value"] - v["lo"], 0.0)], [max(v["hi"] - v["value"], 0.0)]], fmt="o",
                        ms=5, capsize=3, lw=1.3, color=color, label=name if k == 0 else None)
            ax.annotate(f"{v['value']:.1f} ({int(v.get('count', 0))})", (v["value"], y), xytext=(5, 3),
                        textcoords="offset points", fontsize=7, color=color)
    ax.set_yticks(range(len(kinds)), kinds)
    ax.set_ylim(len(kinds) - 0.5, -0.5)
    right = max(ax.get_xlim()[1], 1.0)
    ax.set_xlim(-0.02 * right, right)  # a margin, so a rate of 0 shows whole
    ax.set_xlabel("collisions per 100 m (95% exact Poisson interval)")
    ax.grid(axis="y", visible=False)
    ax.legend(loc="lower right")
    return Fig("rates-by-world", "Collisions per 100 m by world kind (95% intervals)",
               "Each driver's collisions per 100 m driven in each world kind of the suite (points, labelled with the rate and, "
               "in brackets, the number of collisions) with exact Poisson 95% intervals (error bars); every driver drove the "
               "same episodes.", fig)


def contacts_figure(summaries: dict[str, dict[str, Any]], fov_deg: float) -> Fig:
    """Where the drivers' collisions touched the chassis: a polar histogram of the contact bearings
    (:data:`server.closedloop.contacts.SECTOR_DEG` sectors, ahead at the top, left on the left),
    one colour per driver, with the camera's field of view shaded."""
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    from server.closedloop.contacts import SECTOR_DEG

    names = [n for n in summaries if summaries[n].get("contacts")]
    fig, (ax,) = new_figure(size=(4.2, 4.2), subplot_kw={"projection": "polar"})
    ax.set_theta_zero_location("N")  # ahead at the top; bearings are positive to the left (counter-clockwise)
    half = math.radians(fov_deg / 2)
    ax.fill_between(np.linspace(-half, half, 32), 0, 1e9, color="#1f77b4", alpha=0.08, lw=0,
                    label=f"camera's field of view ({fov_deg:.0f}°)")
    width = math.radians(SECTOR_DEG) * 0.85 / max(len(names), 1)
    top = 1
    for i, name in enumerate(names):
        sec = summaries[name]["sectors"]
        angles = [math.radians(float(k)) + (i - (len(names) - 1) / 2) * width for k in sec]
        counts = [int(v) for v in sec.values()]
        top = max(top, *counts)
        s = summaries[name]
        ax.bar(angles, counts, width=width, color=driver_color(name, i), alpha=0.85,
               label=f"{name}: {s['unseen']} of {s['contacts'] - s.get('people', 0)} unseen for {s['recent_s']:g} s"
                     + (f"; {s['people']} with people" if s.get("people") else ""))
    ax.set_ylim(0, top * 1.1)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True, nbins=4))  # counts
    ax.set_xticks([math.radians(a) for a in range(0, 360, 45)],
                  ["ahead", "45° L", "left", "135° L", "behind", "135° R", "right", "45° R"])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), fontsize=7)
    return Fig("contact-bearings", "Where collisions touched the robot",
               "Collisions each driver drove into (take-overs' own left out), counted by the bearing of the contact point off "
               f"the robot's heading in {SECTOR_DEG}° sectors (ahead at the top, left on the left). The shaded wedge is the "
               "camera's field of view. The legend counts the contacts whose point no frame showed in the second before the "
               "contact (looking back along the episode, from the camera 0.16 m ahead of the centre, walls in the way): "
               "what a one-frame policy could not see as it closed in.", fig)


@styled
def closedloop_figures(summary: dict[str, Any], episodes: dict[str, list[EpisodeResult]]) -> list[Fig]:
    """The closed-loop report's figures: the rates with their intervals, the steering-level shares,
    then one figure per episode with every driver's run of it side by side (all drivers drive the
    same planned episodes)."""
    names = list(summary["drivers"])
    out = [rates_figure({n: summary["drivers"][n]["aggregate"] for n in names})]
    if all("by_world" in summary["drivers"][n] for n in names) and len({w for n in names
                                                                       for w in summary["drivers"][n]["by_world"]}) > 1:
        out.append(worlds_figure({n: summary["drivers"][n]["by_world"] for n in names}))
    out += [levels_figure({n: summary["drivers"][n]["aggregate"]["level_share"] for n in names})]
    touched = {n: summary["drivers"][n]["contacts"] for n in names if (summary["drivers"][n].get("contacts") or {}).get("contacts")}
    if touched:
        out.append(contacts_figure(touched, float(summary.get("settings", {}).get("camera_fov_deg", CAMERA_FOV_DEG))))
    count = max((len(episodes.get(n, [])) for n in names), default=0)
    for i in range(count):
        runs = [(n, episodes[n][i], summary["drivers"][n]["episodes"][i]) for n in names if i < len(episodes.get(n, []))]
        ep = runs[0][1]
        out.append(episode_figure(ep.preset, ep.seed, runs, index=i))
    return out


def finite(v: Any) -> bool:
    """A real, finite number (intervals of nothing driven are NaN)."""
    return isinstance(v, (int, float)) and math.isfinite(v)


@styled
def curve_figure(points: list[dict[str, Any]], expert: dict[str, Any] | None, key: str = "collisions_per_100m",
                 label: str = "collisions per 100 m") -> Fig:
    """The DAgger curve: ``points[i][key]`` ({value, lo, hi}) per iteration as points with error
    bars for their intervals, and the expert's value and interval as a line and band."""
    fig, (ax,) = new_figure(size=(5.2, 3.2))
    pts = [(p["iteration"], p[key]) for p in points if p.get(key) and finite(p[key].get("value"))]
    ex = (expert or {}).get(key)
    if ex and finite(ex.get("value")):
        ax.axhspan(ex["lo"], ex["hi"], color=DRIVER_COLORS["expert"], alpha=0.15, lw=0, label="expert, 95% interval")
        ax.axhline(ex["value"], color=DRIVER_COLORS["expert"], lw=1.6, label=f"expert ({ex['value']:.2f})")
    if pts:
        xs = [i for i, _ in pts]
        ys = [v["value"] for _, v in pts]
        err = [[max(v["value"] - v["lo"], 0.0) for _, v in pts], [max(v["hi"] - v["value"], 0.0) for _, v in pts]]
        ax.errorbar(xs, ys, yerr=err, color=PALETTE[0], marker="o", ms=5, lw=1.4, capsize=4, label="policy, 95% interval")
        for x, (_, v) in zip(xs, pts):
            ax.annotate(f"{v['value']:.2f}", (x, v["value"]), textcoords="offset points", xytext=(6, 4), fontsize=7,
                        color=PALETTE[0])
        ax.set_xticks(xs)
        ax.set_xlim(min(xs) - 0.3, max(xs) + 0.5)  # room for the last point's value label
    ax.set_ylim(bottom=0)
    ax.set_xlabel("DAgger iteration (0 = the starting run)")
    ax.set_ylabel(label)
    ax.legend(loc="best")
    return Fig("dagger-curve", f"DAgger: {label} per iteration",
               f"{label[0].upper() + label[1:]} on the suite after each DAgger iteration (points, with 95% exact Poisson "
               "intervals as error bars) and the expert on the same episodes (line, with its interval as a band).", fig)
