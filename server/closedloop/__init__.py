"""Closed-loop evaluation of exported models in the MuJoCo sim (the paper's future work).

``run_closed_loop`` (in :mod:`server.closedloop.runner`) is the entry point; episodes, metrics and
the HTML report live in their own modules. Nothing heavy is imported here.
"""
