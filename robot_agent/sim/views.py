"""The names of what the sim expert can perceive, importable without numpy or MuJoCo.

The command lines offer these as ``--expert-view`` choices; :mod:`robot_agent.sim.expert` says
what each one sees.
"""

from __future__ import annotations

VIEWS = ("full", "camera", "camera-memory")
"""``full``: the whole world; ``camera``: what the camera sees now; ``camera-memory``: that, plus
what it saw over the last seconds, kept where it was."""

MEMORY_S = 5.0
"""How long the ``"camera-memory"`` view keeps a seen surface: 0.5 m of driving at 0.1 m/s, more
than the chassis needs to pass a corner that has just left the frame."""

VIEW_HELP = ("the whole world (full), only what its camera sees now (camera), or that plus what it "
             f"saw in the last {MEMORY_S:g} s (camera-memory)")
"""One phrase for the command lines' help texts."""
