"""True stage tracking, transition judging and failure classification (batched over envs).

A task supplies, every control step, which stages' *activity* the robot is doing, (N, S) bool, and
whether the current stage's completion condition holds, (N,) bool. The tracker owns the workflow
logic that is the same for every task:

* Stage i ends when it completes, when the robot starts the activity of a later stage
  (abandonment), or after ``time_limit`` s. At the end the task's ``evaluate(stage, mask)`` returns
  quality success, failure flags and raw signals; the tracker adds its own flags.
* Transition into stage i (i >= 1) succeeds when, after stage i-1 ends, stage i's activity is the
  next activity seen, within ``transition_limit`` s. Another stage's activity first is an
  out-of-order failure (STF); nothing within the limit is ``not_started`` (STF).
  Stabilisation activity (holding the workpiece) may continue through later stages and never counts
  as out of order. Polishing a region of an earlier stage again (re-polishing) marks the current
  stage ``out_of_order``.
* ``prompt(mask)`` records that the harness advanced the workflow into the current stage after a
  failed transition, and restarts that stage's clock.
* ``skip_to(mask, target)`` jumps over the stages before ``target`` without judging them (the
  harness's simplified workflows); they are recorded in ``skipped``.
* Failure category of a failed stage: the first failure rule (task data file) whose flag is set,
  else OTH.
"""

from __future__ import annotations

from typing import Callable

import torch

from .task_config import FAILURE_CATEGORIES, PROCESS_KINDS, StageSpec

TRACKER_FLAGS = ("out_of_order", "not_started", "timeout")
CATEGORY_CODES = {"": 0, **{c: i + 1 for i, c in enumerate(FAILURE_CATEGORIES)}}

# evaluate(stage_index, env_mask (N,) bool) -> (success (N,), flags {name: (N,) bool}, raw {name: (N,) float})
Evaluator = Callable[[int, torch.Tensor], tuple[torch.Tensor, dict, dict]]


class StageTracker:
    """Batched workflow state. Shapes: N envs, S stages, F flags, R raw signals."""

    def __init__(self, stages: tuple[StageSpec, ...], failure_rules: tuple[tuple[str, str], ...],
                 flag_names: tuple[str, ...], raw_names: tuple[str, ...], num_envs: int, dt: float,
                 device: torch.device | str = "cpu"):
        self.stages = stages
        self.num_stages = S = len(stages)
        self.rules = failure_rules
        self.flag_names = tuple(dict.fromkeys(TRACKER_FLAGS + tuple(flag_names)))
        self.raw_names = tuple(raw_names)
        unknown = [s for s, _ in failure_rules if s not in self.flag_names]
        if unknown:
            raise ValueError(f"failure rules name unknown signals {unknown}; known: {', '.join(self.flag_names)}")
        self.dt = dt
        self.device = torch.device(device)
        self._stage_ids = torch.arange(S, device=self.device).unsqueeze(0)   # (1, S)
        self._rows = torch.arange(num_envs, device=self.device)                # (N,)
        self.time_limit = torch.tensor([s.time_limit for s in stages], device=self.device)
        self.transition_limit = torch.tensor([s.transition_limit for s in stages], device=self.device)
        self.is_holding = torch.tensor([s.kind == "stabilise" for s in stages], device=self.device)
        self.is_polish = torch.tensor([s.kind in PROCESS_KINDS for s in stages], device=self.device)
        N, F, R = num_envs, len(self.flag_names), len(self.raw_names)
        z = dict(device=self.device)
        self.stage = torch.zeros(N, dtype=torch.long, **z)
        self.t_in_stage = torch.zeros(N, **z)
        self.since_prev_end = torch.zeros(N, **z)
        self.started = torch.zeros(N, S, dtype=torch.bool, **z)
        self.ooo = torch.zeros(N, S, dtype=torch.bool, **z)
        self.done = torch.zeros(N, S, dtype=torch.bool, **z)
        self.success = torch.zeros(N, S, dtype=torch.bool, **z)
        self.category = torch.zeros(N, S, dtype=torch.long, **z)
        self.flags = torch.zeros(N, S, F, dtype=torch.bool, **z)
        self.raw = torch.zeros(N, S, R, **z)
        self.end_time = torch.full((N, S), -1.0, **z)
        self.trans_done = torch.zeros(N, S, dtype=torch.bool, **z)
        self.trans_success = torch.zeros(N, S, dtype=torch.bool, **z)
        self.trans_reason = torch.zeros(N, S, dtype=torch.long, **z)  # 0 ok/pending, 1 out_of_order, 2 not_started
        self.prompted = torch.zeros(N, S, dtype=torch.bool, **z)
        self.skipped = torch.zeros(N, S, dtype=torch.bool, **z)
        self.elapsed = torch.zeros(N, **z)

    # ------------------------------------------------------------------ state
    _STATE = ("stage", "t_in_stage", "since_prev_end", "started", "ooo", "done", "success", "category", "flags",
              "raw", "end_time", "trans_done", "trans_success", "trans_reason", "prompted", "skipped", "elapsed")

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self._STATE}

    def load_state_tensors(self, state: dict[str, torch.Tensor]) -> None:
        for k in self._STATE:
            cur = getattr(self, k)
            setattr(self, k, state[k].to(device=cur.device, dtype=cur.dtype).clone())

    def reset(self, env_idx: torch.Tensor) -> None:
        for k in self._STATE:
            t = getattr(self, k)
            t[env_idx] = -1.0 if k == "end_time" else 0

    @property
    def workflow_done(self) -> torch.Tensor:
        """(N,) bool: every stage has ended."""
        return self.stage >= self.num_stages

    def current_onehot(self) -> torch.Tensor:
        """(N, S) bool one-hot of the current stage (all False when the workflow is done)."""
        return torch.nn.functional.one_hot(self.stage.clamp(max=self.num_stages), self.num_stages + 1)[:, :-1].bool()

    # ------------------------------------------------------------------ step
    def step(self, activity: torch.Tensor, complete: torch.Tensor, evaluate: Evaluator) -> torch.Tensor:
        """Advance one control step. Returns (N,) bool: envs whose stage ended this step."""
        S, dt = self.num_stages, self.dt
        live = ~self.workflow_done
        self.elapsed += dt
        self.t_in_stage = torch.where(live, self.t_in_stage + dt, self.t_in_stage)
        self.since_prev_end = torch.where(live, self.since_prev_end + dt, self.since_prev_end)
        cur = self.stage.clamp(max=S - 1)
        onehot = self.current_onehot()
        own = (activity & onehot).any(dim=1) & live
        idx = self._stage_ids
        countable = activity & ~self.is_holding.unsqueeze(0) & ~onehot
        later = (countable & (idx > cur.unsqueeze(1))).any(dim=1) & live
        earlier_polish = (countable & (idx < cur.unsqueeze(1)) & self.is_polish.unsqueeze(0)).any(dim=1) & live
        other = later | earlier_polish

        # transition into the current stage (not for stage 0)
        rows = self._rows
        judging = live & (cur > 0) & ~self.trans_done[rows, cur]
        if judging.any():     # (the masked writes below cost more than this check on one CPU env)
            ok = judging & own & ~other
            bad_order = judging & ~own & other
            late = judging & ~own & ~other & (self.since_prev_end > self.transition_limit[cur])
            finished = ok | bad_order | late
            self.trans_done[rows[finished], cur[finished]] = True
            self.trans_success[rows[ok], cur[ok]] = True
            self.trans_reason[rows[bad_order], cur[bad_order]] = 1
            self.trans_reason[rows[late], cur[late]] = 2

        self.started[rows[own], cur[own]] = True
        started = self.started[rows, cur]
        ooo = earlier_polish & started
        if ooo.any():
            self.ooo[rows[ooo], cur[ooo]] = True

        ended = live & (complete | (later & started) | (self.t_in_stage > self.time_limit[cur]))
        if ended.any():
            self._end_stage(ended, cur, complete, evaluate)
        return ended

    def _end_stage(self, ended, cur, complete, evaluate: Evaluator) -> None:
        for s in torch.unique(cur[ended]).tolist():
            mask = ended & (cur == s)
            success, flags, raw = evaluate(s, mask)
            started = self.started[:, s]
            flags = dict(flags)
            flags["out_of_order"] = flags.get("out_of_order", torch.zeros_like(mask)) | self.ooo[:, s]
            flags["not_started"] = ~started
            flags["timeout"] = started & ~complete & (self.t_in_stage > self.time_limit[s])
            ok = success & started & ~flags["out_of_order"]
            fvec = torch.stack([flags.get(n, torch.zeros_like(mask)).bool() for n in self.flag_names], dim=1)
            rvec = torch.stack([torch.as_tensor(raw.get(n, torch.zeros(len(mask)))).float() for n in self.raw_names],
                               dim=1) if self.raw_names else self.raw[:, s]
            cat = torch.full_like(cur, CATEGORY_CODES["OTH"])
            assigned = torch.zeros_like(mask)
            for name, category in self.rules:
                hit = fvec[:, self.flag_names.index(name)] & ~assigned
                cat = torch.where(hit, torch.full_like(cat, CATEGORY_CODES[category]), cat)
                assigned |= hit
            cat = torch.where(ok, torch.zeros_like(cat), cat)
            self.done[mask, s] = True
            self.success[mask, s] = ok[mask]
            self.flags[mask, s] = fvec[mask]
            self.raw[mask, s] = rvec[mask]
            self.category[mask, s] = cat[mask]
            self.end_time[mask, s] = self.elapsed[mask]
        self.stage = torch.where(ended, self.stage + 1, self.stage)
        self.t_in_stage = torch.where(ended, torch.zeros_like(self.t_in_stage), self.t_in_stage)
        self.since_prev_end = torch.where(ended, torch.zeros_like(self.since_prev_end), self.since_prev_end)

    def prompt(self, mask: torch.Tensor) -> None:
        """The harness advanced envs ``mask`` into their current stage: restart its clock, record it."""
        cur = self.stage.clamp(max=self.num_stages - 1)
        mask = mask & ~self.workflow_done
        self.prompted[mask, cur[mask]] = True
        self.t_in_stage[mask] = 0.0
        self.since_prev_end[mask] = 0.0
        self.started[mask, cur[mask]] = False

    def skip_to(self, mask: torch.Tensor, target: int) -> torch.Tensor:
        """Move envs ``mask`` from their current stage to ``target`` (0..S), marking the stages in
        between as skipped (not done, not judged); clocks restart as after a stage end. Returns
        the (N, S) bool mask of the stages this call jumped over."""
        S = self.num_stages
        mask = mask & ~self.workflow_done
        idx = torch.arange(S, device=self.device).unsqueeze(0)
        jumped = mask.unsqueeze(1) & (idx >= self.stage.unsqueeze(1)) & (idx < int(target))
        self.skipped |= jumped
        self.stage = torch.where(mask, torch.full_like(self.stage, int(target)), self.stage)
        self.t_in_stage[mask] = 0.0
        self.since_prev_end[mask] = 0.0
        return jumped

    def transition_failure_category(self) -> torch.Tensor:
        """(N, S) category codes of failed transitions (always STF), 0 where ok or pending."""
        failed = self.trans_done & ~self.trans_success
        return torch.where(failed, torch.full_like(self.category, CATEGORY_CODES["STF"]), torch.zeros_like(self.category))
