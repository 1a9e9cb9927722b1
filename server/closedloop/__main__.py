"""``python -m server.closedloop RUN...``: ``steerlab closedloop`` with JSON-line progress (the UI's job process)."""

from server.cli.closedloop import closedloop

closedloop.main(prog_name="python -m server.closedloop")
