"""``python -m server.closedloop``: see :func:`server.closedloop.runner.main`."""

import sys

from server.closedloop.runner import main

sys.exit(main())
