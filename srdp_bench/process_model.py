"""The *calibrated* roughness model and the per-stage feasible sets a policy may use.

Two sources, both public to a policy:

* the calibration file ``srdp_bench/data/calibration/<task>.json`` written by
  ``python -m srdp_bench.calibrate --task <task>``: the log-linear law fitted to calibration passes
  in the env (shared exponents, per-stage C_s, reference values, fit quality). It holds fitted
  values only, never the simulator's true law;
* the task data file (``srdp_bench.tasks.task_config.load_task_config``): per process stage the
  executable bands, rate limits, target roughness and tolerance, spindle preset and control period.
  Only those protocol fields are read; the file's ``[process]`` section (the simulator's law) and
  ``stage_factor`` are not.

The law, in the units of the task file (N, rpm, m/s, um):

    log Ra_hat = log C_s + alpha log(F / F_ref) + beta log(omega / omega_ref) + gamma log(v / v_ref)

With the stage preset omega_bar the spindle term folds into ``log C_bar_s = log C_s + beta
log(omega_bar / omega_ref)`` (the paper's Eq. stagewise_roughness_model), and the roughness band
``|log Ra_hat - log Ra*| <= tol`` is the strip ``|alpha log F + gamma log v - b| <= tol`` in
(log F, log v) with ``b = log Ra* - log C_bar_s + alpha log F_ref + gamma log v_ref``.

Everything here is torch (CPU or any device), batched over leading axes and differentiable in F and
v; nothing touches an env.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

CALIBRATION_DIR = Path(__file__).resolve().parent / "data" / "calibration"
CALIBRATION_FORMAT = "srdp-bench-calibration/1"
# floor (N, m/s, rpm) applied before taking logs, so noisy or negative samples stay finite
LOG_FLOOR = 1e-6


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable, malformed or does not match the task; the message
    names the file."""


def calibration_path(task: str) -> Path:
    """The shipped calibration file of ``task`` (it need not exist)."""
    return CALIBRATION_DIR / f"{task}.json"


# ----------------------------------------------------------------------------- the fitted law
@dataclass(frozen=True)
class CalibratedLaw:
    """Fitted log-linear roughness law (see the module docstring).

    ``log_C`` maps process-stage names to log C_s (natural log, Ra in um). ``residual_std`` is the
    fit's residual standard deviation in log Ra, ``r2`` its coefficient of determination;
    ``stderr`` the per-parameter standard errors (keys ``alpha``, ``beta``, ``gamma``,
    ``log_C[<stage>]``). ``source`` is the file it came from (None when built in code).
    """

    task: str
    task_version: str
    alpha: float
    beta: float
    gamma: float
    log_C: dict[str, float]
    F_ref: float
    omega_ref: float
    v_ref: float
    residual_std: float
    r2: float = float("nan")
    stderr: dict[str, float] = field(default_factory=dict)
    source: Path | None = None

    def __post_init__(self):
        where = f"calibration file {self.source}: " if self.source else ""
        nums = dict(alpha=self.alpha, beta=self.beta, gamma=self.gamma, F_ref=self.F_ref,
                    omega_ref=self.omega_ref, v_ref=self.v_ref, residual_std=self.residual_std)
        bad = [k for k, v in nums.items() if not math.isfinite(float(v))]
        bad += [f"log_C[{k}]" for k, v in self.log_C.items() if not math.isfinite(float(v))]
        if bad:
            raise CalibrationFileError(f"{where}non-finite calibration values: {', '.join(bad)}")
        if min(self.F_ref, self.omega_ref, self.v_ref) <= 0:
            raise CalibrationFileError(f"{where}reference values must be positive")
        if not self.log_C:
            raise CalibrationFileError(f"{where}no per-stage coefficients (log_C is empty)")
        if self.gamma == 0:
            raise CalibrationFileError(f"{where}gamma = 0: feed has no effect, the law cannot be inverted for v")

    @property
    def stages(self) -> tuple[str, ...]:
        return tuple(self.log_C)

    def C(self, stage: str) -> float:
        return math.exp(self.log_C[self._check_stage(stage)])

    def _check_stage(self, stage: str) -> str:
        if stage not in self.log_C:
            raise KeyError(f"no calibrated coefficient for stage {stage!r}; calibrated: {', '.join(self.log_C)}")
        return stage

    def _log_C_of(self, stage, like: torch.Tensor) -> torch.Tensor:
        if isinstance(stage, str):
            return torch.as_tensor(self.log_C[self._check_stage(stage)], dtype=like.dtype, device=like.device)
        table = torch.tensor([self.log_C[s] for s in self.stages], dtype=like.dtype, device=like.device)
        return table[torch.as_tensor(stage, device=like.device).long()]

    def log_ra(self, F, omega, v, stage: str | torch.Tensor) -> torch.Tensor:
        """Predicted log Ra (natural log of um), broadcast over F (N), omega (rpm), v (m/s).

        ``stage`` is a stage name, or a long tensor of indices into :attr:`stages` that broadcasts
        with the inputs. Inputs are floored at ``LOG_FLOOR`` before the logs (gradients are zero
        below the floor).
        """
        F = torch.as_tensor(F, dtype=torch.get_default_dtype()) if not torch.is_tensor(F) else F
        omega = torch.as_tensor(omega, dtype=F.dtype, device=F.device)
        v = torch.as_tensor(v, dtype=F.dtype, device=F.device)
        return (self._log_C_of(stage, F)
                + self.alpha * torch.log(F.clamp(min=LOG_FLOOR) / self.F_ref)
                + self.beta * torch.log(omega.clamp(min=LOG_FLOOR) / self.omega_ref)
                + self.gamma * torch.log(v.clamp(min=LOG_FLOOR) / self.v_ref))

    def ra(self, F, omega, v, stage) -> torch.Tensor:
        """Predicted Ra (um)."""
        return torch.exp(self.log_ra(F, omega, v, stage))

    def log_C_bar(self, stage: str, omega: float) -> float:
        """log C_bar_s = log C_s + beta log(omega / omega_ref): the stage-wise coefficient at a preset speed."""
        return self.log_C[self._check_stage(stage)] + self.beta * math.log(omega / self.omega_ref)

    def feed_for(self, target_ra: float, F: float, omega: float, stage: str) -> float:
        """Feed (m/s) on the calibrated iso-roughness curve for ``target_ra`` (um) at F (N), omega (rpm)."""
        rest = self.log_C[self._check_stage(stage)] + self.alpha * math.log(F / self.F_ref) \
            + self.beta * math.log(omega / self.omega_ref)
        return self.v_ref * math.exp((math.log(target_ra) - rest) / self.gamma)

    # ------------------------------------------------------------------ file I/O
    @classmethod
    def from_file(cls, path: str | Path, task: str | None = None) -> "CalibratedLaw":
        """Load a calibration file; ``task`` (if given) must match the file's task.

        Raises :class:`CalibrationFileError` naming the file when it is missing, not JSON, of
        another format or task, or lacks a field.
        """
        path = Path(path)
        if not path.is_file():
            hint = f"; run `python -m srdp_bench.calibrate --task {task}`" if task else ""
            raise CalibrationFileError(f"calibration file {path} not found{hint}")
        try:
            raw = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationFileError(f"calibration file {path} is not readable JSON: {exc}") from exc
        if not isinstance(raw, dict) or raw.get("format") != CALIBRATION_FORMAT:
            got = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
            raise CalibrationFileError(f"calibration file {path}: format {got!r}, expected {CALIBRATION_FORMAT!r}")
        if task is not None and raw.get("task") != task:
            raise CalibrationFileError(f"calibration file {path} is for task {raw.get('task')!r}, not {task!r}")
        try:
            law, fit = raw["law"], raw["fit"]
            log_C = {str(k): float(v) for k, v in law["log_C"].items()}
            return cls(task=str(raw["task"]), task_version=str(raw["task_version"]), alpha=float(law["alpha"]),
                       beta=float(law["beta"]), gamma=float(law["gamma"]), log_C=log_C, F_ref=float(law["F_ref"]),
                       omega_ref=float(law["omega_ref"]), v_ref=float(law["v_ref"]),
                       residual_std=float(fit["residual_std"]), r2=float(fit.get("r2", float("nan"))),
                       stderr={str(k): float(v) for k, v in fit.get("stderr", {}).items()}, source=path)
        except CalibrationFileError:
            raise   # raised by __post_init__, already naming the file
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CalibrationFileError(f"calibration file {path} is malformed: missing or bad field ({exc!r})") from exc

    @classmethod
    def load(cls, task: str, path: str | Path | None = None) -> "CalibratedLaw":
        """The shipped calibration of ``task`` (or the file at ``path``)."""
        return cls.from_file(calibration_path(task) if path is None else path, task=task)


# ----------------------------------------------------------------------------- feasible sets
@dataclass(frozen=True)
class ProcessStageSpec:
    """One process stage's protocol data (task file units): the paper's Omega_P and target.

    ``index`` is the stage's position in the task's full stage table (the stage label a policy
    infers). Bands are ``(min, max)``; ``force_rate`` N/s and ``feed_rate`` m/s^2 are r_F, r_v;
    ``dt`` s is the control period; ``spindle_rpm`` the stage preset omega_bar.
    """

    name: str
    index: int
    kind: str
    region: str
    force_band: tuple[float, float]
    feed_band: tuple[float, float]
    force_rate: float
    feed_rate: float
    target_ra: float
    log_tolerance: float
    spindle_rpm: float
    dt: float

    def __post_init__(self):
        for nm, (lo, hi) in (("force_band", self.force_band), ("feed_band", self.feed_band)):
            if not (0 < lo < hi):
                raise ValueError(f"stage {self.name!r}: {nm} must satisfy 0 < min < max, got {(lo, hi)}")
        for nm in ("force_rate", "feed_rate", "target_ra", "log_tolerance", "spindle_rpm", "dt"):
            if not getattr(self, nm) > 0:
                raise ValueError(f"stage {self.name!r}: {nm} must be positive")

    @property
    def max_force_step(self) -> float:
        """r_F dt (N per control step)."""
        return self.force_rate * self.dt

    @property
    def max_feed_step(self) -> float:
        """r_v dt (m/s per control step)."""
        return self.feed_rate * self.dt


def process_stages(task: str) -> dict[str, ProcessStageSpec]:
    """Process stages (polish, chamfer) of ``task``'s data file, by name, in workflow order."""
    from srdp_bench.tasks.task_config import PROCESS_KINDS, load_task_config

    cfg = load_task_config(task)
    out = {}
    for st in cfg.stages:
        if st.kind not in PROCESS_KINDS:
            continue
        out[st.name] = ProcessStageSpec(
            name=st.name, index=st.index, kind=st.kind, region=str(st["region"]),
            force_band=tuple(float(x) for x in st["force_band"]), feed_band=tuple(float(x) for x in st["feed_band"]),
            force_rate=float(st["force_rate"]), feed_rate=float(st["feed_rate"]), target_ra=float(st["target_ra"]),
            log_tolerance=float(st["log_tolerance"]), spindle_rpm=float(st["spindle_rpm"]), dt=float(cfg.dt))
    return out


@dataclass(frozen=True)
class StageTable:
    """Per-stage constants as tensors indexed by the *full* task stage index (shape (S,)), so a
    batch of stage labels gathers its rows. Non-process stages have ``is_process = False`` and
    placeholder values (1.0) elsewhere.

    Strip: ``|alpha log F + gamma log v - b| <= log_tolerance`` (see the module docstring).
    """

    alpha: float
    gamma: float
    is_process: torch.Tensor      # (S,) bool
    b: torch.Tensor               # (S,) log-space strip centre
    log_target: torch.Tensor      # (S,) log Ra*
    log_C_bar: torch.Tensor       # (S,) log C_bar_s at the preset, in units where F, v are divided by F_ref, v_ref
    log_tolerance: torch.Tensor   # (S,) the task's success tolerance on |log Ra - log Ra*|
    F_min: torch.Tensor
    F_max: torch.Tensor
    v_min: torch.Tensor
    v_max: torch.Tensor
    dF: torch.Tensor              # (S,) r_F dt
    dv: torch.Tensor              # (S,) r_v dt
    omega: torch.Tensor           # (S,) preset rpm
    F_ref: float
    v_ref: float

    def gather(self, stage_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rows for a batch of stage indices (B,): a dict of (B,) tensors (the fields above)."""
        idx = torch.as_tensor(stage_idx, device=self.b.device).long()
        names = ("is_process", "b", "log_target", "log_C_bar", "log_tolerance", "F_min", "F_max", "v_min", "v_max",
                 "dF", "dv", "omega")
        return {n: getattr(self, n)[idx] for n in names}

    def float64_columns(self, names: tuple[str, ...]) -> np.ndarray:
        """The fields ``names`` stacked as one float64 numpy array (S, len(names)) (``is_process``
        as 0 / 1), built once per table and names: the hot paths index it per chunk."""
        out = self._float64.get(names)
        if out is None:
            out = self._float64[names] = torch.stack([getattr(self, n).double() for n in names], 1).detach().cpu().numpy()
        return out

    @functools.cached_property
    def _float64(self) -> dict[tuple[str, ...], np.ndarray]:
        return {}

    def to(self, device=None, dtype=None) -> "StageTable":
        kw = {}
        for n, v in ((f.name, getattr(self, f.name)) for f in dataclasses.fields(self)):
            if torch.is_tensor(v):
                kw[n] = v.to(device=device) if v.dtype == torch.bool else v.to(device=device, dtype=dtype)
            else:
                kw[n] = v
        return StageTable(**kw)


@dataclass(frozen=True)
class ProcessModel:
    """The calibrated law plus the task's process-stage feasible sets (what SRDP's constraints use)."""

    task: str
    law: CalibratedLaw
    stages: dict[str, ProcessStageSpec]
    num_stages: int
    stage_names: tuple[str, ...]

    @classmethod
    def load(cls, task: str, calibration: str | Path | CalibratedLaw | None = None) -> "ProcessModel":
        """Model of ``task``: the shipped calibration (or ``calibration``: a path or a law) and the
        task file's process stages. The calibration's task version and stage names must match the
        task file (:class:`CalibrationFileError` naming the file otherwise)."""
        from srdp_bench.tasks.task_config import load_task_config

        law = calibration if isinstance(calibration, CalibratedLaw) else CalibratedLaw.load(task, calibration)
        cfg = load_task_config(task)
        where = law.source if law.source is not None else "calibration"
        if law.task_version != cfg.version:
            raise CalibrationFileError(
                f"{where} was fitted on task data {law.task_version!r}, but {cfg.path} is {cfg.version!r}; "
                f"re-run `python -m srdp_bench.calibrate --task {task}`")
        stages = process_stages(task)
        if set(law.log_C) != set(stages):
            raise CalibrationFileError(f"{where} calibrates stages {sorted(law.log_C)}, but the process stages of "
                                       f"{cfg.path} are {sorted(stages)}")
        return cls(task=task, law=law, stages=stages, num_stages=len(cfg.stages), stage_names=cfg.stage_names)

    def spec(self, stage: str | int) -> ProcessStageSpec:
        if isinstance(stage, int):
            stage = self.stage_names[stage]
        if stage not in self.stages:
            raise KeyError(f"{stage!r} is not a process stage; process stages: {', '.join(self.stages)}")
        return self.stages[stage]

    def log_ra(self, F, v, stage: str, omega=None) -> torch.Tensor:
        """Predicted log Ra at the stage preset (or ``omega``), batched over F and v."""
        return self.law.log_ra(F, self.spec(stage).spindle_rpm if omega is None else omega, v, stage)

    def strip(self, stage: str, omega: float | None = None) -> tuple[float, float, float]:
        """(alpha, gamma, b) of the roughness strip |alpha log F + gamma log v - b| <= tol, F in N, v in m/s."""
        sp = self.spec(stage)
        w = sp.spindle_rpm if omega is None else omega
        L = self.law
        b = math.log(sp.target_ra) - L.log_C_bar(stage, w) + L.alpha * math.log(L.F_ref) + L.gamma * math.log(L.v_ref)
        return L.alpha, L.gamma, b

    def table(self, device=None, dtype=torch.float32) -> StageTable:
        """Per-stage tensors over the full stage table (see :class:`StageTable`)."""
        S, L = self.num_stages, self.law
        cols: dict[str, list[float]] = {k: [1.0] * S for k in (
            "b", "log_target", "log_C_bar", "log_tolerance", "F_min", "F_max", "v_min", "v_max", "dF", "dv", "omega")}
        is_proc = [False] * S
        for name, sp in self.stages.items():
            i = sp.index
            is_proc[i] = True
            cols["b"][i] = self.strip(name)[2]
            cols["log_target"][i] = math.log(sp.target_ra)
            cols["log_C_bar"][i] = L.log_C_bar(name, sp.spindle_rpm)
            cols["log_tolerance"][i] = sp.log_tolerance
            cols["F_min"][i], cols["F_max"][i] = sp.force_band
            cols["v_min"][i], cols["v_max"][i] = sp.feed_band
            cols["dF"][i], cols["dv"][i] = sp.max_force_step, sp.max_feed_step
            cols["omega"][i] = sp.spindle_rpm
        t = {k: torch.tensor(v, dtype=dtype, device=device) for k, v in cols.items()}
        return StageTable(alpha=L.alpha, gamma=L.gamma, is_process=torch.tensor(is_proc, device=device),
                          F_ref=L.F_ref, v_ref=L.v_ref, **t)


def stage_indices(model: ProcessModel, names: Sequence[str]) -> torch.Tensor:
    """Long tensor of full-table stage indices for stage names."""
    return torch.tensor([model.stage_names.index(n) for n in names], dtype=torch.long)
