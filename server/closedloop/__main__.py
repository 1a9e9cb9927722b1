"""``python -m server.closedloop``: see :func:`server.closedloop.cli.main`."""

import sys

from server.closedloop.cli import main

sys.exit(main())
