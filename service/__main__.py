"""``python -m radarmap.service``: the same as ``radarmap serve``."""

import sys

from radarmap.service.server import main

sys.exit(main())
