"""srdp-bench tasks (the ``srdp_bench.tasks`` package).

Importing this package registers every srdp-bench environment with gymnasium:
``CoatingPolishing-v1`` (``coating_polishing``).
"""

from . import coating_polishing

__all__ = ["coating_polishing"]
