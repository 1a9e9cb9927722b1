"""``python -m server.cli``: the ``steerlab`` command (also what ``torchrun -m server.cli train`` runs)."""

from server.cli import main

main()
