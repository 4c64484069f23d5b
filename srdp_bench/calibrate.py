"""Calibration CLI: ``python -m srdp_bench.calibrate --task coating|inner [options]``.

Runs calibration passes in the env and fits the log-linear roughness law a policy may use:

    log Ra = log C_s + alpha log(F/F_ref) + beta log(omega/omega_ref) + gamma log(v/v_ref)

(shared exponents, one C_s per process stage) by least squares, then writes
``srdp_bench/data/calibration/<task>.json`` atomically (see :mod:`srdp_bench.process_model` for the
reader and ``docs/srdp-constraints.md`` for the method and the shipped results).

A calibration pass is one episode of the scripted expert with fixed commands on the process
stages (``make_expert(..., process_override={stage: (F, v, omega)})``): each process stage of the
episode polishes its region with one grid point's commands. When the stage ends, the pass reads
the achieved mean force and feed of the stage (``info["stage_signals"]``), the mean spindle speed
over the stage's polishing steps (``info["spindle_rpm"]``) and the final Ra at the region's
measurement points (``info["ra_points_<region>"]``). One observation = the mean of log Ra over the
points of one stage of one episode. Every process stage sees every grid point (the stages of one
episode get different points: slow feeds are paired with fast ones so an episode fits its time
limit).

Rules that keep an observation out of the fit (documented in the file, counted in the report):

* planned out, before running: Preston dose ``F omega / v`` (N rpm s / m) below ``min_dose``.
  Ra relaxes toward its equilibrium at a rate set by the removed depth, which grows with
  ``F omega`` times the dwell (~ 1 / v); a pass with a low dose ends before Ra has reached
  equilibrium, and its Ra still remembers the initial surface (biased high). The default threshold
  comes from a pilot over a wide grid (docs/srdp-constraints.md);
* after running: the stage did not end, ended by timeout, or ended under-covered.

Every pass is stored in the file (commands, stage means, per-step medians, Ra, flags, residual), so
``--refit`` re-fits it with other ``--regressors`` or a higher ``--min-dose`` without the env.

Modules: the passes (:mod:`srdp_bench.calibration_passes`, which runs the env), the fit
(:mod:`srdp_bench.law_fit`), and here the configuration, the file, ``--check``, ``--refit`` and the CLI.

``--check`` compares a fitted file with the nominal law in the task data file (the paper's
values: C * stage_factor per stage, alpha, beta, gamma) and exits 1 when an exponent differs by
more than ``--check-tol``. The nominal law is read only here, never by the fit or by a policy.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
import math
import os
import platform
import sys
import time
import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from srdp_bench.atomic_io import atomic_write_text  # noqa: E402
from srdp_bench.evaluation.protocol import protocol_seed_ranges  # noqa: E402
from srdp_bench.calibration_passes import PassRecord, fit_records, judge, run_passes  # noqa: E402
from srdp_bench.law_fit import LawFit, dose, format_fit  # noqa: E402
from srdp_bench.process_model import CALIBRATION_FORMAT, CalibratedLaw, calibration_path  # noqa: E402

# Seeds used elsewhere, which calibration episodes must not reuse: demonstrations, dev seeds (9001
# and up), the README's GIF seeds (5001-5024) and the tests' small seeds, all below 10 000; and the
# protocol file's seeds (read from the file, :func:`protocol_seed_ranges`).
BELOW_PROTOCOL_SEEDS = (0, 9999)
GRIDS_FILE = Path(__file__).parent / "data" / "calibration_grids.toml"
GRID_KEYS = ("forces", "rpms", "feeds", "min_dose")


def load_grids(path: Path = GRIDS_FILE) -> dict[str, dict]:
    """Per-task default grids (forces N, rpms, feeds m/s, min_dose N rpm s / m) from ``path``; a
    file that is missing, malformed or lacks a key is a ValueError naming it."""
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: cannot read the calibration grids: {e}") from None
    for task, grid in data.items():
        missing = [k for k in GRID_KEYS if k not in grid] if isinstance(grid, dict) else list(GRID_KEYS)
        if missing:
            raise ValueError(f"{path}: [{task}] lacks {', '.join(missing)}")
    return data


DEFAULT_GRIDS = load_grids()
TASKS = tuple(DEFAULT_GRIDS)


def reserved_seed_ranges() -> list[tuple[int, int]]:
    """The seed ranges calibration must not use: below 10 000 and the shipped protocols' seeds."""
    return [BELOW_PROTOCOL_SEEDS, *protocol_seed_ranges()]


def _overlaps_reserved(first: int, last: int) -> list[tuple[int, int]]:
    return [(a, b) for a, b in reserved_seed_ranges() if first <= b and last >= a]


@dataclass
class CalibrateConfig:
    """Calibration passes and the fit (``python -m srdp_bench.calibrate --help``)."""

    task: Literal["coating", "inner"] = "coating"
    """Task to calibrate."""
    forces: tuple[float, ...] | None = None
    """Commanded normal forces (N); default: the task's grid (srdp_bench/data/calibration_grids.toml)."""
    rpms: tuple[float, ...] | None = None
    """Commanded spindle speeds (rpm); default: the task's grid."""
    feeds: tuple[float, ...] | None = None
    """Commanded feeds (m/s); default: the task's grid."""
    min_dose: float | None = None
    """Grid points with F*omega/v below this (N rpm s/m) are not run (not relaxed); default: the task's."""
    repeats: int = 1
    """Passes per grid point and stage (each on its own seed)."""
    seed: int = 30001
    """Seed of the first episode; episode i uses seed + i (must avoid the reserved seed ranges)."""
    regressors: Literal["achieved", "median", "commanded"] = "achieved"
    """Fit on the stage's achieved means (``stage_signals`` mean_force / mean_feed and the mean
    spindle speed), on the medians of the per-step force and feed over its polishing steps (robust
    to the near-zero-feed steps of turns), or on the commands."""
    out: Path | None = None
    """Calibration file to write (or to check); default srdp_bench/data/calibration/<task>.json."""
    check: bool = False
    """Do not run: compare the file at --out with the task file's nominal law and print the differences."""
    refit: bool = False
    """Do not run: re-fit the passes stored in --out (with --regressors and --min-dose) and rewrite it."""
    check_tol: float = 0.05
    """--check fails (exit 1) when an exponent differs from the nominal by more than this."""
    max_episodes: int | None = None
    """Run only the first N episodes of the plan (smoke runs; the file then says so)."""
    threads: int = 1
    """torch threads for the env (the env step is small tensor ops; one thread shares a machine best)."""
    stage_time_limit: float = 60.0
    """Time limit (s) of every stage in the calibration passes, instead of the task data's: the slow
    grid points need up to 40 s in a stage, longer than the benchmark allows a policy."""
    quiet: bool = False

    def __post_init__(self):
        if self.task not in DEFAULT_GRIDS:
            raise ValueError(f"unknown task {self.task!r}; valid: {', '.join(TASKS)}")
        grid = DEFAULT_GRIDS[self.task]
        self.forces = tuple(float(x) for x in (grid["forces"] if self.forces is None else self.forces))
        self.rpms = tuple(float(x) for x in (grid["rpms"] if self.rpms is None else self.rpms))
        self.feeds = tuple(float(x) for x in (grid["feeds"] if self.feeds is None else self.feeds))
        self.min_dose = float(grid["min_dose"] if self.min_dose is None else self.min_dose)
        self.out = calibration_path(self.task) if self.out is None else Path(self.out)
        for name in ("forces", "rpms", "feeds"):
            vals = getattr(self, name)
            if not vals or any(not (math.isfinite(x) and x > 0) for x in vals):
                raise ValueError(f"--{name} must be positive finite numbers, got {vals}")
            if len(set(vals)) < 2:
                raise ValueError(f"--{name} needs at least two distinct levels to identify its exponent, got {vals}")
        if self.min_dose < 0:
            raise ValueError(f"--min-dose must be >= 0, got {self.min_dose}")
        if self.repeats < 1:
            raise ValueError(f"--repeats must be >= 1, got {self.repeats}")
        if not (math.isfinite(self.stage_time_limit) and self.stage_time_limit > 0):
            raise ValueError(f"--stage-time-limit must be > 0 s, got {self.stage_time_limit}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"--max-episodes must be >= 1, got {self.max_episodes}")
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")
        if not self.check_tol > 0:
            raise ValueError(f"--check-tol must be positive, got {self.check_tol}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.check and self.refit:
            raise ValueError("--check and --refit exclude each other")
        if not (self.check or self.refit):
            if not self.grid():
                raise ValueError(f"no grid point has dose F*omega/v >= --min-dose {self.min_dose:g}")
            last = self.seed + self.num_episodes() - 1
            clash = _overlaps_reserved(self.seed, last)
            if clash:
                raise ValueError(f"episode seeds {self.seed}..{last} overlap reserved seed ranges {clash} "
                                 "(protocol, demonstration and test seeds); pick another --seed, e.g. 30001")

    # ------------------------------------------------------------------ the plan
    def full_grid(self) -> list[tuple[float, float, float]]:
        """Every (F, v, omega) of the Cartesian grid (the expert override's order)."""
        return [(F, v, w) for F, w, v in itertools.product(self.forces, self.rpms, self.feeds)]

    def grid(self) -> list[tuple[float, float, float]]:
        """The grid points that are run: those with dose F omega / v >= min_dose."""
        return [p for p in self.full_grid() if dose(*p) >= self.min_dose]

    def num_episodes(self) -> int:
        n = len(self.grid()) * self.repeats
        return n if self.max_episodes is None else min(n, self.max_episodes)


# ----------------------------------------------------------------------------- the file
def _git_commit() -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def build_document(cfg: CalibrateConfig, records: Sequence[PassRecord], facts: dict, fit: LawFit,
                   wall_s: float, argv: Sequence[str] | None = None) -> dict:
    """The calibration file's JSON content (format ``CALIBRATION_FORMAT``)."""
    from srdp_bench import __version__

    F_ref, omega_ref, v_ref = facts["refs"]
    planned_out = [p for p in cfg.full_grid() if dose(*p) < cfg.min_dose]
    included = [r for r in records if r.included]
    resid = iter(fit.residuals)
    rows = []
    for r in records:
        d = asdict(r)
        d["residual"] = next(resid) if r.included else None
        rows.append(d)
    return {
        "format": CALIBRATION_FORMAT,
        "task": cfg.task,
        "env_id": facts["env_id"],
        "task_version": facts["task_version"],
        "law": {
            "form": "log Ra = log C_s + alpha log(F/F_ref) + beta log(omega/omega_ref) + gamma log(v/v_ref)",
            "units": {"Ra": "um", "F": "N", "omega": "rpm", "v": "m/s", "log": "natural"},
            "alpha": fit.alpha, "beta": fit.beta, "gamma": fit.gamma,
            "log_C": fit.log_C, "C": {k: math.exp(v) for k, v in fit.log_C.items()},
            "F_ref": F_ref, "omega_ref": omega_ref, "v_ref": v_ref,
        },
        "fit": {
            "method": "ordinary least squares (numpy.linalg.lstsq), shared exponents, one log C_s per stage",
            "regressors": cfg.regressors,
            "observation": "mean of log Ra over the region's measurement points at the stage's end",
            "n": fit.n, "dof": fit.dof, "r2": fit.r2, "residual_std": fit.residual_std,
            "stderr": fit.stderr, "stderr_cluster_by_episode": fit.stderr_cluster,
        },
        "grid": {"forces": list(cfg.forces), "rpms": list(cfg.rpms), "feeds": list(cfg.feeds),
                 "repeats": cfg.repeats, "order": "(F, v, omega)", "stage_time_limit_s": cfg.stage_time_limit},
        "exclusion": {
            "min_dose": cfg.min_dose,
            "rule": "planned out: F*omega/v < min_dose (not relaxed to equilibrium); after the pass: stage not "
                    "ended, ended by timeout, or under-covered",
            "planned_out": [list(p) for p in planned_out],
            "excluded_after_run": sum(1 for r in records if not r.included),
            "included": len(included),
        },
        "seeds": [cfg.seed, cfg.seed + len({r.episode for r in records}) - 1] if records else [],
        "passes": rows,
        "provenance": {
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "package_version": __version__,
            "git_commit": _git_commit(),
            "command": "python -m srdp_bench.calibrate " + " ".join(argv if argv is not None else sys.argv[1:]),
            "wall_s": round(wall_s, 1),
            "episodes": len({r.episode for r in records}),
            "partial_plan": cfg.max_episodes is not None,
            "python": platform.python_version(),
            "numpy": np.__version__,
            "libraries": _library_versions(),
        },
    }


def _library_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("torch", "mani-skill", "sapien", "gymnasium"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def write_atomic(path: Path, doc: dict) -> None:
    """Write JSON to ``path`` atomically (:func:`srdp_bench.atomic_io.atomic_write_text`)."""
    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")


# ----------------------------------------------------------------------------- reports
def nominal_law(task: str) -> dict[str, float]:
    """The task file's nominal law (the paper's values): alpha, beta, gamma, log_C[<stage>]."""
    from srdp_bench.tasks.task_config import PROCESS_KINDS, load_task_config

    cfg = load_task_config(task)
    pr = cfg["process"]
    out = dict(alpha=float(pr["alpha"]), beta=float(pr["beta"]), gamma=float(pr["gamma"]))
    for st in cfg.stages:
        if st.kind in PROCESS_KINDS:
            out[f"log_C[{st.name}]"] = math.log(float(pr["C"]) * float(st["stage_factor"]))
    return out


def check_file(path: Path, task: str, tol: float) -> tuple[str, bool]:
    """(report, ok): fitted vs nominal per parameter; ok when every exponent is within ``tol``."""
    law = CalibratedLaw.from_file(path, task=task)
    nom = nominal_law(task)
    fitted = dict(alpha=law.alpha, beta=law.beta, gamma=law.gamma, **{f"log_C[{k}]": v for k, v in law.log_C.items()})
    lines = [f"{path} (task data {law.task_version}, R^2 {law.r2:.4f}, residual std {law.residual_std:.4f}) "
             "vs the nominal law of the task file:",
             f"  {'parameter':40s} {'fitted':>9s} {'nominal':>9s} {'diff':>9s} {'diff/se':>8s}"]
    ok = True
    for k in nom:
        if k not in fitted:
            lines.append(f"  {k:40s} missing from the file")
            ok = False
            continue
        d = fitted[k] - nom[k]
        se = law.stderr.get(k, float("nan"))
        flag = ""
        if k in ("alpha", "beta", "gamma") and abs(d) > tol:
            ok, flag = False, f"  > tol {tol:g}"
        lines.append(f"  {k:40s} {fitted[k]:+9.4f} {nom[k]:+9.4f} {d:+9.4f} {d / se if se > 0 else float('nan'):+8.2f}{flag}")
    lines.append("  C_s (exp of log_C): " + ", ".join(f"{k} {law.C(k):.4f} (nominal {math.exp(nom[f'log_C[{k}]']):.4f})"
                                                    for k in law.log_C))
    lines.append("exponents within tolerance" if ok else "exponents OUT of tolerance")
    return "\n".join(lines), ok


def refit_file(cfg: CalibrateConfig, argv: Sequence[str] | None = None, log=print) -> dict:
    """Re-fit the passes stored in ``cfg.out`` with ``cfg.regressors`` and ``cfg.min_dose`` (no env)
    and rewrite the file; grid, seeds and the original provenance are kept."""
    law = CalibratedLaw.from_file(cfg.out, task=cfg.task)   # validates format and task
    doc = json.loads(Path(cfg.out).read_text())
    known = set(PassRecord.__dataclass_fields__)
    records = [PassRecord(**{k: v for k, v in row.items() if k in known}) for row in doc["passes"]]
    for r in records:
        judge(r, cfg.min_dose)
    stages = list(law.log_C)
    fit = fit_records(records, stages, (law.F_ref, law.omega_ref, law.v_ref), cfg.regressors)
    resid = iter(fit.residuals)
    doc["passes"] = [dict(asdict(r), residual=next(resid) if r.included else None) for r in records]
    doc["law"].update(alpha=fit.alpha, beta=fit.beta, gamma=fit.gamma, log_C=fit.log_C,
                      C={k: math.exp(v) for k, v in fit.log_C.items()})
    doc["fit"].update(regressors=cfg.regressors, n=fit.n, dof=fit.dof, r2=fit.r2, residual_std=fit.residual_std,
                      stderr=fit.stderr, stderr_cluster_by_episode=fit.stderr_cluster)
    doc["exclusion"].update(min_dose=cfg.min_dose, included=fit.n,
                            excluded_after_run=sum(1 for r in records if not r.included))
    doc["provenance"]["refit"] = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m srdp_bench.calibrate " + " ".join(argv if argv is not None else sys.argv[1:])}
    write_atomic(cfg.out, doc)
    if not cfg.quiet:
        log(format_fit(fit))
        log(f"rewrote {cfg.out}")
    return doc


# ----------------------------------------------------------------------------- CLI
def calibrate(cfg: CalibrateConfig, argv: Sequence[str] | None = None, log=print) -> dict:
    """Run the passes, fit, write the file; returns the document."""
    t0 = time.perf_counter()
    if not cfg.quiet:
        n_planned_out = len(cfg.full_grid()) - len(cfg.grid())
        log(f"calibrating {cfg.task}: {len(cfg.grid())} grid points x {cfg.repeats} "
            f"({n_planned_out} planned out by min_dose {cfg.min_dose:g}), {cfg.num_episodes()} episodes, "
            f"seeds {cfg.seed}..{cfg.seed + cfg.num_episodes() - 1}", flush=True)
    records, facts = run_passes(cfg, log=log)
    fit = fit_records(records, facts["stages"], facts["refs"], cfg.regressors)
    wall = time.perf_counter() - t0
    doc = build_document(cfg, records, facts, fit, wall, argv)
    write_atomic(cfg.out, doc)
    if not cfg.quiet:
        out_n = sum(1 for r in records if not r.included)
        log(f"{len(records)} passes, {out_n} excluded after the run")
        for r in records:
            if not r.included:
                log(f"  excluded: episode {r.episode} {r.stage} cmd ({r.F_cmd:g}, {r.v_cmd:g}, {r.omega_cmd:g}): {r.reason}")
        log(format_fit(fit, wall))
        log(f"wrote {cfg.out}")
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = tyro.cli(CalibrateConfig, args=argv, prog="python -m srdp_bench.calibrate",
                       description="Calibration passes in the env and the least-squares fit of the roughness law.")
    except ValueError as e:
        print(f"srdp_bench.calibrate: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help (0) or a bad flag / failed validation (2, message printed by tyro)
        return int(e.code or 0)
    if cfg.refit:
        try:
            refit_file(cfg, argv)
        except (ValueError, KeyError, TypeError) as e:
            print(f"srdp_bench.calibrate: {e}", file=sys.stderr)
            return 2
        return 0
    if cfg.check:
        try:
            report, ok = check_file(cfg.out, cfg.task, cfg.check_tol)
        except (ValueError, FileNotFoundError) as e:
            print(f"srdp_bench.calibrate: {e}", file=sys.stderr)
            return 2
        print(report)
        return 0 if ok else 1
    try:
        calibrate(cfg, argv)
    except ValueError as e:   # too few usable passes for the fit: nothing is written
        print(f"srdp_bench.calibrate: {e}; no file written", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
