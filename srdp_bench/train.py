"""Training CLI: ``python -m srdp_bench.train --policy dp --task coating [options]``.

``--policy`` picks the registered trainer (``dp``, ...); the remaining options are that trainer's
config class (:class:`srdp_bench.training.TrainConfig` or a subclass with the method's own fields),
parsed with tyro and validated before anything runs. Bad values, demo files that are missing, not
HDF5, for another task or naming none, and an ``--out`` that cannot be used exit with status 2
and one line naming the flag or file. ``--help``
after ``--policy NAME`` lists them. See ``docs/training.md`` and :mod:`srdp_bench.training`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

# Idle OpenMP threads sleep instead of spinning. On a shared 2-core machine a spinning second thread
# fights whatever else runs: measured 130 samples/s with the default policy against 537 with this
# (and 528 with one thread) while another process held one core. Must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import tyro  # noqa: E402


def main(argv: Sequence[str] | None = None) -> int:
    from srdp_bench import MissingExtraError
    from srdp_bench.training import available_trainers, get_trainer, train

    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--policy", default="dp")
    known, _ = pre.parse_known_args(argv)
    try:
        trainer = get_trainer(known.policy)
    except ValueError as e:
        print(f"srdp_bench.train: {e}", file=sys.stderr)
        return 2
    try:
        default = trainer.config_cls(policy=known.policy)
        cfg = tyro.cli(trainer.config_cls, args=argv, default=default, prog="python -m srdp_bench.train",
                       description=f"Train a diffusion policy (trainable: {', '.join(available_trainers())}).")
    except ValueError as e:
        print(f"srdp_bench.train: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # tyro: --help (0) or a bad flag / failed validation (2, message printed)
        return int(e.code or 0)
    try:
        train(cfg, trainer)
    except ValueError as e:
        print(f"srdp_bench.train: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # our own FileExistsError/FileNotFoundError, or a folder that cannot be written
        print(f"srdp_bench.train: {f'{e.filename}: {e.strerror}' if e.filename else e}", file=sys.stderr)
        return 2
    except MissingExtraError as e:
        print(f"srdp_bench.train: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
