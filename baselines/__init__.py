"""srdp-bench baselines (the ``srdp_bench.baselines`` package).

Importing this package registers every built-in policy with :mod:`srdp_bench.policies`.
"""

from . import dp, expert

__all__ = ["dp", "expert"]
