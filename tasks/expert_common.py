"""What the scripted experts of every task share: plan state, the pad-support loop, pauses, the
feed an operator picks from the nominal law, and the tool orientation toward a surface normal.

An expert acts only through the env's action interface but may read privileged scene state, as a
human operator sees the scene. Subclasses implement ``_new_plan(rng)`` (one env's episode plan,
drawn from the expert's seed) and ``_act_one(i)`` (one env's action, (18,)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .process_controller import ACTION_DIM
from .task_config import PROCESS_KINDS

PAD_HOVER = 0.03           # m above the pad where the fast approach ends
SUPPORT_SEEK_SPEED = 0.03  # m/s descent toward the pad until it is touched
SUPPORT_GAIN = 1.0e-3      # m / (N s), support force loop gain
SUPPORT_MAX_RATE = 0.01    # m/s, cap on the loop's correction speed
SUPPORT_FILTER = 0.3       # first-order filter coefficient per step on the measured support force
SLOW_FEED_FACTOR = 0.4     # feed multiplier under the ``slow_feed`` fault


@dataclass
class PlanBase:
    """Per-env expert state shared by every task. ``style`` is the task's operator style: it has
    ``force`` (N), ``feed_error``, ``drift_amp``, ``drift_period`` (s), ``support_force`` (N),
    ``pauses`` (s)."""

    style: object
    phase: str = ""
    t: float = 0.0
    left_z_offset: float = 0.0
    support_filt: float = 0.0
    pause_left: float = 0.0
    pauses_used: int = 0


class ScriptedExpert:
    """Base of the task experts. ``env`` is the unwrapped task env; ``seed`` drives the style;
    ``faults`` names entries of the subclass's ``FAULTS`` that make it err on purpose;
    ``process_override`` maps process-stage names to fixed commands ``(F N, v m/s, omega rpm)``
    used instead of the operator's choices (calibration passes)."""

    FAULTS: dict[str, str] = {}

    def __init__(self, env, seed: int = 0, faults: tuple[str, ...] = (),
                 process_override: dict[str, tuple[float, float, float]] | None = None):
        unknown = [f for f in faults if f not in self.FAULTS]
        if unknown:
            raise ValueError(f"unknown expert faults {unknown}; valid: {', '.join(self.FAULTS)}")
        process = {st.name for st in env.cfg.stages if st.kind in PROCESS_KINDS}
        bad = sorted(set(process_override or {}) - process)
        if bad:
            raise ValueError(f"process_override names {bad}; process stages: {', '.join(sorted(process))}")
        self.override = dict(process_override or {})
        self.faults = frozenset(faults)
        self.env = env
        self.seed = seed
        self.dt = env.cfg.dt
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.seed = seed
        rng = np.random.default_rng(self.seed)
        self.plans = [self._new_plan(rng) for _ in range(self.env.num_envs)]

    def _new_plan(self, rng: np.random.Generator) -> PlanBase:
        raise NotImplementedError

    def act(self, obs=None, info=None) -> torch.Tensor:
        """(N, 18) action for every env (``obs`` and ``info`` unused: the expert reads the scene)."""
        self._before_act()
        a = torch.zeros(self.env.num_envs, ACTION_DIM)
        for i in range(self.env.num_envs):
            a[i] = self._act_one(i)
        return a.to(self.env.device)

    def on_prompt(self, stage: int) -> None:
        """The env was moved into ``stage``'s entry state (prompting or a skipped workflow): restart
        every env's plan at that stage's first phase."""
        for i, plan in enumerate(self.plans):
            plan.phase, plan.pause_left = self._entry_phase(i, stage), 0.0
            if float(self.env.support_force[i]) < 1.0:   # not pressing the pad: seek it from the hover
                plan.left_z_offset, plan.support_filt = PAD_HOVER, 0.0
            elif self.env.cfg.stages[stage].kind in PROCESS_KINDS:   # entry state: pad pressed
                plan.left_z_offset = -self.env.cfg["press"]["entry_depth"]
                plan.support_filt = float(self.env.support_force[i])

    def follows_scene(self, i: int) -> bool:
        """Whether env i's plan is in a phase whose command is a feedback law of the scene: a process
        traverse, which follows the path from wherever the tool is and never falls back. There the
        expert labels any state a learned policy leads it to (on-policy relabelling); elsewhere its
        phase checks assume it drove the arms itself."""
        plan = self.plans[i]
        return plan.pause_left <= 0 and plan.phase.endswith("_traverse")

    def _entry_phase(self, i: int, stage: int) -> str:
        """Hook: the first phase of stage ``stage`` (set any plan fields that phase needs)."""
        raise NotImplementedError

    def _before_act(self) -> None:
        """Hook: refresh per-step scene quantities shared by every env's ``_act_one``."""

    def _act_one(self, i: int) -> torch.Tensor:
        raise NotImplementedError

    # ------------------------------------------------------------------ shared skills
    def _tool_rotation(self, normal_w: torch.Tensor, i: int = 0) -> torch.Tensor:
        """Tool frame with z into the surface; the free spin about z keeps the current tool x axis."""
        z = -normal_w / torch.linalg.norm(normal_w)
        x0 = self.env.controller.ref_rot[i, 1, :, 0].cpu()
        x = x0 - z * (x0 @ z)
        x = x / torch.linalg.norm(x)
        y = torch.linalg.cross(z, x)
        return torch.stack([x, y, z], dim=1)

    def _force(self, st, preferred: float) -> float:
        """Normal force (N) commanded in stage ``st``: the override's, else ``preferred``."""
        return self.override[st.name][0] if st.name in self.override else preferred

    def _rpm(self, st) -> float:
        """Spindle speed (rpm) commanded in stage ``st``: the override's, else the stage preset."""
        return self.override[st.name][2] if st.name in self.override else st["spindle_rpm"]

    def _feed(self, plan: PlanBase, st, force: float | None = None) -> float:
        """Feed (m/s) for stage ``st``: the override's; else the nominal iso-roughness feed at the
        preferred force (``force``, default the style's), with the operator's error and slow drift,
        inside the feed band."""
        if st.name in self.override:
            return self.override[st.name][1]
        law, s = self.env.law, plan.style
        force = s.force if force is None else force
        v = law.feed_for(st["target_ra"], force, st["spindle_rpm"], st["stage_factor"]) * (1 + s.feed_error)
        if "slow_feed" in self.faults:
            v *= SLOW_FEED_FACTOR
        v *= 1 + s.drift_amp * math.sin(2 * math.pi * plan.t / s.drift_period)
        lo, hi = st["feed_band"]
        return float(min(max(v, lo * 1.05), hi * 0.95))

    def _support_loop(self, plan: PlanBase, support: float) -> None:
        """Move the pad press point: slow descent until touch, then a low-gain loop on the filtered force."""
        plan.support_filt += SUPPORT_FILTER * (support - plan.support_filt)
        if plan.support_filt < 0.5 and support < 1.0:
            step = -SUPPORT_SEEK_SPEED * self.dt
        else:
            step = -SUPPORT_GAIN * (plan.style.support_force - plan.support_filt) * self.dt
            step = min(max(step, -SUPPORT_MAX_RATE * self.dt), SUPPORT_MAX_RATE * self.dt)
        plan.left_z_offset = min(max(plan.left_z_offset + step, -0.03), PAD_HOVER)

    def _pause(self, plan: PlanBase) -> None:
        plan.pause_left = plan.style.pauses[plan.pauses_used % len(plan.style.pauses)]
        plan.pauses_used += 1
