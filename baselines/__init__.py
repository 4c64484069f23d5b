"""srdp-bench baselines (the ``srdp_bench.baselines`` package).

Importing this package registers every built-in policy with :mod:`srdp_bench.policies`.
"""

import warnings

# `python -m srdp_bench.baselines.<module>` (e.g. bc_mlp's training CLI) imports this package, and so the
# module, before running it; runpy then warns. The module's own `__main__` guard makes that safe.
warnings.filterwarnings("ignore", message=r"'srdp_bench\.baselines\.[a-z_0-9]+' found in sys\.modules after import",
                        category=RuntimeWarning)

from . import acp, bc_mlp, dp, expert  # noqa: E402
from . import hil, srdp  # noqa: E402

__all__ = ["acp", "bc_mlp", "dp", "expert", "hil", "srdp"]
