"""How each kind of workflow stage runs: one small class per stage kind.

The env builds one stage object per row of its task's stage table, from its ``STAGE_CLASSES``
(kind -> class). A stage object owns its kind's share of the episode:

* ``completion(mine, dt)``: (N,) whether the stage's completion condition holds this control
  step, for the envs ``mine`` (N,) whose current stage it is (it advances its own timers and
  accumulators);
* ``evaluate()``: at the stage's end, (success (N,), flags {name: (N,) bool}, raw {name: (N,)});
* ``enter()``: the entry state that ``prompt_stage`` builds (CPU backend, one env);
* ``finish_skipped(jumped)``: what a passed stage leaves, for the envs the harness jumps over it.

The shared kinds live here: ``stabilise`` (:class:`StabiliseStage`) and the process kinds
``polish`` and ``chamfer`` (:class:`ProcessStage`, which also works its surface region every
control step and owns that region's initial state). A task adds its own kinds, or refines these,
in its own ``*_stages`` module and names them in its env's ``STAGE_CLASSES``.

State: accumulators and timers are slots of the env's ``acc`` (N, A) and ``timers`` (N, T), so
that they are saved with the task state and cleared when a stage ends; the shared slots are
numbered here, a task's own from ``N_SHARED_ACC`` and ``N_SHARED_TIMERS`` on.
"""

from __future__ import annotations

import torch

from .process_controller import I_FORCE
from .process_sim import SurfaceRegion, smooth_field
from .task_config import StageSpec

# accumulator slots the shared kinds use
ACC_ENGAGED, ACC_F, ACC_F2, ACC_LOST, ACC_CUT, ACC_VIB, ACC_SUP, ACC_SUP_N, ACC_FEED, ACC_POLISH = range(10)
N_SHARED_ACC = 10
TIMER_HOLD, TIMER_LEAVE = 0, 1
N_SHARED_TIMERS = 2
ENTRY_HOVER = 0.04         # m: spindle TCP off the surface at a process stage's entry
GRIPPER_OPEN = 0.04        # m per finger
# Gripper pointing down, fingers closing along world x.
LEFT_DOWN = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T


def frame_with_z(z: torch.Tensor) -> torch.Tensor:
    """(1, 3, 3) rotation whose z axis is ``z`` (1, 3) and whose x axis is as close to world x as possible."""
    z = z / torch.linalg.norm(z, dim=-1, keepdim=True)
    x = torch.tensor([[1.0, 0.0, 0.0]]) - z * z[:, :1]
    x = x / torch.linalg.norm(x, dim=-1, keepdim=True)
    return torch.stack([x, torch.linalg.cross(z, x), z], dim=-1)


class StageKind:
    """One stage of a task's workflow as its env runs it; ``env`` is the ``PolishingTaskEnv``."""

    def __init__(self, env, st: StageSpec):
        self.env, self.st = env, st

    @property
    def index(self) -> int:
        return self.st.index

    def completion(self, mine: torch.Tensor, dt: float) -> torch.Tensor:
        """(N,) the stage's completion condition holds (only ``mine`` entries are used)."""
        raise NotImplementedError(f"stage kind {self.st.kind!r} has no completion rule")

    def evaluate(self) -> tuple[torch.Tensor, dict, dict]:
        """(success (N,), flags, raw) at the end of the stage."""
        raise NotImplementedError(f"stage kind {self.st.kind!r} has no evaluation")

    def enter(self) -> None:
        """Build the stage's prompt entry state (CPU backend, one env); default: none is needed."""

    def finish_skipped(self, jumped: torch.Tensor) -> None:
        """Leave what a passed stage leaves for the envs ``jumped`` (N,) over it; default: nothing."""

    def hold_timer(self, slot: int, holds: torch.Tensor, mine: torch.Tensor, dt: float) -> torch.Tensor:
        """Advance timer ``slot`` by ``dt`` s where ``mine & holds``, reset it where ``mine`` and not
        ``holds``, leave it elsewhere; returns the timer (N,) s."""
        timers = self.env.timers
        t = timers[:, slot]
        timers[:, slot] = torch.where(mine & holds, t + dt, torch.where(mine, 0.0, t))
        return timers[:, slot]


class StabiliseStage(StageKind):
    """``stabilise``: the left arm holds the workpiece's support pad with a force in band for ``hold_time``."""

    def completion(self, mine, dt):
        env, st = self.env, self.st
        lo, hi = st["support_force"]
        holding = env.holding
        inband = holding & (env.support_force >= lo) & (env.support_force <= hi)
        held = self.hold_timer(TIMER_HOLD, inband, mine, dt)
        env.acc[:, ACC_SUP] += (mine & holding).float() * env.support_force
        env.acc[:, ACC_SUP_N] += (mine & holding).float()
        return held >= st["hold_time"]

    def evaluate(self):
        acc = self.env.acc
        success = self.env.timers[:, TIMER_HOLD] >= self.st["hold_time"]
        flags = {"support_unstable": ~success}
        raw = {"support_force": acc[:, ACC_SUP] / acc[:, ACC_SUP_N].clamp(min=1)}
        return success, flags, raw


class ProcessStage(StageKind):
    """``polish`` and ``chamfer``: the roughness process on the stage's surface region.

    Complete when the region's coverage is reached and the disc has been off it for
    ``leave_time``; successful when no quality flag is set (coverage, roughness band, depth, edge
    cuts, contact and support stability, plus a task's own from :meth:`evaluate_extra`). A task
    subclass supplies the region (:meth:`build_region`) and the entry point (:meth:`entry_point`).
    """

    @property
    def region(self) -> SurfaceRegion:
        return self.env.regions[self.st["region"]]

    # ---- the region
    def build_region(self) -> SurfaceRegion:
        """Hook: the stage's ``SurfaceRegion`` (called when the scene is built)."""
        raise NotImplementedError(f"{type(self).__name__} builds no surface region")

    def initial_ra(self, ra_mean: float, g: torch.Generator) -> torch.Tensor:
        """Initial Ra (M,) um of one env's region: the episode mean on a smooth random field."""
        region = self.region
        field = smooth_field(region.uv.cpu(), 1, g)[0]
        return (ra_mean * self.st.params.get("initial_ra_scale", 1.0)
                * (1 + self.env.cfg["process"]["initial_ra_field"] * field))

    def init_region_extra(self, env_id: int, g: torch.Generator) -> None:
        """Hook: draw region state beyond Ra (e.g. burrs) for one env (after its Ra and noise draws)."""

    # ---- every control step
    def work(self, touching: torch.Tensor, spinning: torch.Tensor, uv: torch.Tensor, height: torch.Tensor,
             law: tuple[torch.Tensor, ...], a: torch.Tensor) -> torch.Tensor:
        """Polish the region where the spinning disc touches it, accumulate the current stage's
        process signals, and return where it is being polished (N,) bool.

        ``touching``/``spinning`` (N,) bool, ``uv`` the disc face in the region's coordinates,
        ``height`` (N,) m above the worked surface, ``law`` the per-env true (C, alpha, beta, gamma),
        ``a`` (N, 18) the sanitised action."""
        env, st, region = self.env, self.st, self.region
        tool = env.cfg["tool"]
        edge = region.geometry.edge_distance(uv)
        in_region = (edge > -tool["head_radius"]) & (edge < st["band"][1] + tool["head_radius"])
        polishing = touching & spinning & in_region
        if polishing.any():
            C, al, be, ga = law
            rpm = env.controller.spindle_rpm
            w = region.patch_weights(uv, tool["head_radius"]) * polishing.unsqueeze(1).float()
            ra_eq = env.law.ra_eq(env.force_meas, rpm, env.feed_meas.clamp(min=1e-4), C * st["stage_factor"],
                                  al, be, ga)
            region.polish(w, ra_eq.unsqueeze(1), env.force_meas, rpm, env.cfg.dt, env.rates)
        mine = env.tracker.stage == st.index
        engaged = mine & in_region & env.controller.process_mode & (height < 0.02)
        self._accumulate(mine, polishing, engaged, edge, a)
        return polishing

    def _accumulate(self, mine, polishing, engaged, edge, a):
        if not bool(mine.any()):    # every term below is masked by ``mine``: nothing to add
            return
        env = self.env
        acc, force = env.acc, env.force_meas
        e = engaged.float()
        acc[:, ACC_ENGAGED] += e
        acc[:, ACC_F] += e * force
        acc[:, ACC_F2] += e * force**2
        lost = engaged & (force < 0.3 * a[:, I_FORCE])
        acc[:, ACC_LOST] += lost.float()
        cut = mine & polishing & (edge < self.st["edge_cut_distance"])
        acc[:, ACC_CUT] += cut.float()
        acc[:, ACC_VIB] = torch.where(mine & engaged, torch.maximum(acc[:, ACC_VIB], env.vibration), acc[:, ACC_VIB])
        acc[:, ACC_FEED] += (mine & polishing).float() * env.feed_meas
        acc[:, ACC_POLISH] += (mine & polishing).float()

    def completion(self, mine, dt):
        env, st = self.env, self.st
        away = ~env.activity[:, st.index] & env.tracker.started[:, st.index]
        left = self.hold_timer(TIMER_LEAVE, away, mine, dt)
        covered = self.region.coverage(st["min_dwell"]) >= st["coverage_required"]
        return covered & (left >= st["leave_time"])

    # ---- at the stage's end
    def evaluate(self):
        env, st, region = self.env, self.st, self.region
        acc = env.acc
        flags, raw = {}, {}
        cov = region.coverage(st["min_dwell"])
        logerr = torch.log(region.ra_points() / st["target_ra"])
        n_eng = acc[:, ACC_ENGAGED].clamp(min=1)
        mean_f = acc[:, ACC_F] / n_eng
        var_f = (acc[:, ACC_F2] / n_eng - mean_f**2).clamp(min=0)
        cv = torch.sqrt(var_f) / mean_f.clamp(min=1e-6)
        loss = acc[:, ACC_LOST] / n_eng
        depth = region.depth.max(1).values
        tol = st["log_tolerance"]
        vib_limit = env.cfg.stages[env._stab_idx]["max_vibration"]
        flags["under_covered"] = cov < st["coverage_required"]
        flags["over_polished"] = (depth > st["depth_limit"]) | (logerr.min(1).values < -tol)
        flags["roughness_out_of_band"] = logerr.abs().max(1).values > tol
        flags["edge_cut"] = acc[:, ACC_CUT] >= 2
        flags["contact_unstable"] = (cv > st["force_cv_limit"]) | (loss > st["contact_loss_limit"])
        flags["support_unstable"] = acc[:, ACC_VIB] > vib_limit
        raw.update(coverage=cov, ra_logerr_max=logerr.max(1).values, ra_logerr_min=logerr.min(1).values,
                   depth_max=depth, edge_cut_steps=acc[:, ACC_CUT], force_cv=cv, contact_loss=loss,
                   vibration_max=acc[:, ACC_VIB], mean_force=mean_f,
                   mean_feed=acc[:, ACC_FEED] / acc[:, ACC_POLISH].clamp(min=1))
        self.evaluate_extra(flags, raw)
        success = ~torch.stack([flags[k] for k in flags], dim=0).any(dim=0)
        return success, flags, raw

    def evaluate_extra(self, flags: dict, raw: dict) -> None:
        """Hook: add the task's own flags (failing the stage when set) and raw signals."""

    # ---- harness hooks
    def entry_point(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Hook: local point (1, 3) ``ENTRY_HOVER`` off the start of the stage's path and the surface normal (1, 3)."""
        raise NotImplementedError(f"{type(self).__name__} has no entry point")

    def enter(self):
        """Spindle TCP ``ENTRY_HOVER`` off the region's path start, tool axis into the surface,
        spindle at the stage's preset speed when ``entry_spindle_on``; after the stabilisation
        stage the gripper also presses the pad, as a passed stabilisation leaves it."""
        env, st = self.env, self.st
        p_l, n_l = self.entry_point()
        n_w = env.to_world(n_l, vec=True)
        env._teleport_tcp(1, env.to_world(p_l), frame_with_z(-n_w))
        env.controller.spindle_rpm[:] = st["spindle_rpm"] if st.params.get("entry_spindle_on", False) else 0.0
        if st.index > env._stab_idx:
            env._press_pad()

    def finish_skipped(self, jumped):
        if bool(jumped.any()):
            self.region.finish_as_passed(jumped, self.st.params)
