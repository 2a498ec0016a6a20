"""``python -m vservo``: the same command line as ``vservo``."""

import sys

from .cli import main

sys.exit(main())
