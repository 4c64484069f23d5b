"""srdp-bench: a ManiSkill3/SAPIEN benchmark for multi-stage robotic polishing.

Importing this package is cheap: it imports nothing heavy. Import ``srdp_bench.tasks`` to register
the environments with gymnasium.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("srdp-bench")
except PackageNotFoundError:  # running from a source tree that was not pip-installed
    __version__ = "0.1.0"

__all__ = ["__version__", "MissingExtraError"]


class MissingExtraError(RuntimeError):
    """An optional dependency a command needs is not installed; the message names the extra (exit 1)."""
