"""``python -m srdp_bench.leaderboard``."""

import sys

from .cli import main

sys.exit(main())
