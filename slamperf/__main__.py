"""Allow ``python -m slamperf``."""

import sys

from slamperf.cli import main

sys.exit(main())
