"""The names of what the sim expert can perceive, importable without numpy or MuJoCo.

The command lines offer these as ``--expert-view`` choices; :mod:`robot_agent.sim.expert` says
what each one sees.
"""

from __future__ import annotations

VIEWS = ("full", "camera", "camera-memory")
"""``full``: the whole world; ``camera``: what the camera sees now; ``camera-memory``: that, plus
what it saw over the last seconds, kept where it was."""

VIEW_HELP = ("the whole world (full), only what its camera sees now (camera), or that plus what it "
             "saw in the last 5 s (camera-memory)")
"""One phrase for the command lines' help texts."""
