"""Scripted expert for CoatingPolishing-v1: the paper's "Human" row.

It acts only through the env's action interface, but may read privileged scene state (cabin
pose, hole geometry, vacuum pose, support force), as a human operator sees the scene. Human-like
variation per episode, all drawn from the expert's own seed:
* force preference inside the feasible band, feed chosen from the *nominal* law for the target
  roughness with a relative error, slow sinusoidal drift of the feed;
* path direction and start point on each hole; number of extra path overlap;
* short pauses between phases; the support force it aims for on the pad.
Per-env state machines; ``act`` returns a (N, 18) action tensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import cabin_scene
from .expert_common import PAD_HOVER, PlanBase, ScriptedExpert
from .stage_kinds import LEFT_DOWN
from .rotations import matrix_to_axis_angle, quat_to_matrix
from .process_controller import (ACTION_DIM, I_FEED, I_FORCE, I_GRIP, I_OMEGA, I_SPINDLE, I_VACUUM, SL_P_LEFT,
                                 SL_P_RIGHT, SL_R_LEFT, SL_R_RIGHT)


@dataclass
class OperatorStyle:
    """One episode's human-like choices (units: N, m/s, s, rad)."""

    force: float
    feed_error: float
    drift_amp: float
    drift_period: float
    directions: tuple[int, int]
    start_phases: tuple[float, float]
    offset_jitter: tuple[float, float]
    support_force: float
    pauses: tuple[float, ...]
    loops: float

    @staticmethod
    def draw(rng: np.random.Generator, stage_force_band: tuple[float, float]) -> "OperatorStyle":
        lo, hi = stage_force_band
        return OperatorStyle(
            force=float(rng.uniform(lo + 0.3 * (hi - lo), lo + 0.6 * (hi - lo))),
            feed_error=float(rng.uniform(-0.05, 0.05)),
            drift_amp=float(rng.uniform(0.0, 0.05)),
            drift_period=float(rng.uniform(4.0, 9.0)),
            directions=tuple(int(x) for x in rng.choice([-1, 1], size=2)),
            start_phases=tuple(float(x) for x in rng.uniform(0, 1, size=2)),
            offset_jitter=tuple(float(x) for x in rng.uniform(-0.0015, 0.0015, size=2)),
            support_force=float(rng.uniform(9.0, 16.0)),
            pauses=tuple(float(x) for x in rng.uniform(0.0, 0.5, size=6)),
            loops=float(rng.uniform(2.05, 2.2)),
        )


@dataclass
class _EnvPlan(PlanBase):
    phase: str = "stab_approach"
    path_phase: float = 0.0
    travelled: float = 0.0
    t_close: float = 0.0
    grasp_offset: torch.Tensor | None = None
    clean_idx: int = 0
    clean_phase: float = 0.0


# Deliberate mistakes for tests and failure-signal demos: name -> what the expert does wrong.
FAULTS = {
    "no_stabilisation": "never presses the pad; polishes once the stabilisation stage has ended",
    "slow_feed": "feeds at 0.4x the iso-roughness feed (off the curve: too smooth), one pass",
    "chatter": "normal-force command jumps between the force band's ends every 2 steps",
    "edge_cut": "runs the path with the disc centre 3 mm from the hole edge",
    "clean_first": "after stabilisation grasps the vacuum and cleans before any polishing",
}
EDGE_CUT_OFFSET = 0.003    # m, disc centre to hole edge under the edge_cut fault
TRAVERSE_MAX_LEAD = 0.004  # m of path the traverse point may run ahead of the tool's nearest point


class CoatingExpert(ScriptedExpert):
    """State-machine expert. ``env`` is the unwrapped CoatingPolishingEnv; ``seed`` drives the style.

    ``faults``: names from ``FAULTS`` that make the expert err on purpose (default none).
    """

    FAULTS = FAULTS

    def __init__(self, env, seed: int = 0, faults: tuple[str, ...] = (), process_override=None):
        self.polish_stages = [s for s in env.cfg.stages if s.kind == "polish"]
        self._curves: dict[tuple[str, float], tuple[torch.Tensor, torch.Tensor]] = {}  # offset curves, sampled
        self._left_down_rotvec = matrix_to_axis_angle(LEFT_DOWN.unsqueeze(0))[0]
        super().__init__(env, seed, faults, process_override)

    def _new_plan(self, rng: np.random.Generator) -> _EnvPlan:
        return _EnvPlan(OperatorStyle.draw(rng, tuple(self.polish_stages[0]["force_band"])))

    # ------------------------------------------------------------------ helpers
    def _region_point(self, i: int, region, phase: float, offset: float, lift: float):
        """World point and outward normal over a region's offset curve (env i)."""
        uv = region.geometry.offset_point(torch.tensor([phase]), offset)
        R = self.env.cfg["panel"]["radius"]
        p_c, n_c = cabin_scene.surface_point(uv, R, lift)
        Rw, origin = self._root_R[i], self._root_p[i]
        return (Rw @ p_c[0]) + origin, Rw @ n_c[0]

    def _pad_point(self, i: int, lift: float):
        panel = self.env.cfg["panel"]
        p_c = torch.tensor([*panel["pad_center"], panel["pad_top_z"] + lift])
        return self._root_R[i] @ p_c + self._root_p[i]

    def _nearest_phase(self, i: int, region, offset: float) -> float:
        """Phase of the offset-curve point nearest to env i's commanded tool reference (surface coords)."""
        R = self.env.cfg["panel"]["radius"]
        face = self.env.to_cabin(self.env.controller.ref_pos[:, 1])[i:i + 1]
        uv, _ = cabin_scene.surface_coords(face, R)
        key = (region.name, round(offset, 6))
        if key not in self._curves:
            phases = torch.arange(256) / 256.0
            self._curves[key] = (phases, region.geometry.offset_point(phases, offset))
        phases, pts = self._curves[key]
        return float(phases[torch.linalg.norm(pts - uv, dim=-1).argmin()])

    # ------------------------------------------------------------------ main
    def _entry_phase(self, i: int, stage: int) -> str:
        kind = self.env.cfg.stages[stage].kind
        if kind == "polish":
            return "sq_approach" if self.env.cfg.stages[stage]["region"] == "square" else "ci_approach"
        if kind == "grasp":
            return "grasp_above"
        if kind == "clean":
            plan = self.plans[i]
            plan.clean_idx = 0
            plan.grasp_offset = self.env.left.tcp.pose.p[i].cpu() - self.env.vacuum.pose.p[i].cpu()
            return "clean_move"
        return "stab_approach"

    def _before_act(self) -> None:
        # targets are placed relative to the mount root, the cabin's rest pose (not its vibrating body)
        root = self.env.cabin.pose
        self._root_R, self._root_p = quat_to_matrix(root.q).cpu(), root.p.cpu()

    def _act_one(self, i: int) -> torch.Tensor:
        env, plan, dt = self.env, self.plans[i], self.dt
        a = torch.zeros(ACTION_DIM)
        a[SL_R_LEFT] = self._left_down_rotvec
        left_tcp = env.left.tcp.pose.p[i].cpu()
        right_ready = env.controller.ref_pos[i, 1].cpu()
        a[SL_P_LEFT] = left_tcp
        a[SL_P_RIGHT] = right_ready
        a[SL_R_RIGHT] = matrix_to_axis_angle(env.controller.ref_rot[i, 1].cpu().unsqueeze(0))[0]
        plan.t += dt
        if plan.pause_left > 0:
            plan.pause_left -= dt
            return self._hold(i, a)
        support = float(env.support_force[i])

        # ---- stabilisation: press the pad with the preferred force and keep it during polishing
        if "no_stabilisation" in self.faults:
            if plan.phase == "stab_approach" and int(env.tracker.stage[i]) >= 1:
                plan.phase = "sq_approach"
        elif plan.phase in ("stab_approach", "stab_press") or plan.phase.startswith(("sq_", "ci_")):
            if plan.phase == "stab_approach":
                target = self._pad_point(i, PAD_HOVER)
                a[SL_P_LEFT] = target
                a[I_GRIP] = 1.0
                if torch.linalg.norm(left_tcp - target) < 0.01:
                    plan.phase = "stab_press"
                    plan.left_z_offset = PAD_HOVER
                    plan.support_filt = 0.0
            else:
                self._support_loop(plan, support)
                a[SL_P_LEFT] = self._pad_point(i, plan.left_z_offset)
                a[I_GRIP] = 1.0
                if plan.phase == "stab_press" and int(env.tracker.stage[i]) >= 1:
                    plan.phase = "grasp_release" if "clean_first" in self.faults else "sq_approach"
                    self._pause(plan)
        if plan.phase.startswith(("sq_", "ci_")):
            k = 0 if plan.phase.startswith("sq_") else 1
            self._polish(i, k, a)
        elif plan.phase.startswith("grasp_"):
            self._grasp(i, a)
        elif plan.phase.startswith("clean_"):
            self._clean(i, a)
        return a

    def _hold(self, i: int, a: torch.Tensor) -> torch.Tensor:
        """During a pause keep the last references (and the pad force if holding)."""
        plan = self.plans[i]
        if plan.phase.startswith(("stab_press", "sq_", "ci_")) and plan.phase != "stab_approach":
            a[SL_P_LEFT] = self._pad_point(i, plan.left_z_offset)
            a[I_GRIP] = 1.0
        if plan.phase.startswith(("grasp_lift", "clean_")):
            a[I_GRIP] = 1.0
        return a

    def _polish(self, i: int, k: int, a: torch.Tensor) -> None:
        env, plan, s = self.env, self.plans[i], self.plans[i].style
        st = self.polish_stages[k]
        region = env.regions[st["region"]]
        prefix = "sq_" if k == 0 else "ci_"
        offset = st["band"][0] + 0.6 * (st["band"][1] - st["band"][0]) + s.offset_jitter[k]
        if "edge_cut" in self.faults:
            offset = EDGE_CUT_OFFSET
        perim = region.geometry.perimeter(offset)
        step = plan.phase[len(prefix):]
        tcp = env.controller.ref_pos[i, 1].cpu()
        if step == "approach":
            plan.path_phase = s.start_phases[k]
            p, n = self._region_point(i, region, plan.path_phase, offset, 0.04)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = matrix_to_axis_angle(self._tool_rotation(n, i).unsqueeze(0))[0]
            if torch.linalg.norm(tcp - p) < 0.004:
                plan.phase = prefix + "descend"
                plan.travelled = 0.0
        elif step == "descend":
            p, n = self._region_point(i, region, plan.path_phase, offset, 0.0)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = matrix_to_axis_angle(self._tool_rotation(n, i).unsqueeze(0))[0]
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
            a[I_FORCE], a[I_FEED] = self._force(st, s.force), self._feed(plan, st)
            if float(env.force_meas[i]) > 0.6 * self._force(st, s.force):
                plan.phase = prefix + "traverse"
        elif step == "traverse":
            v = self._feed(plan, st)
            plan.travelled += v * self.dt
            # follow the tool, but never fall back or stall: a target offset (a policy's chunk error)
            # at a corner can make the nearest curve point stand still while the disc presses on; nor run
            # away from a tool that does not follow (a policy that drives it: the label stays near the tool)
            near = self._nearest_phase(i, region, offset)
            ahead = ((near - plan.path_phase) * s.directions[k] + 0.5) % 1.0 - 0.5
            min_step = 0.5 * v * self.dt / perim
            step_on = min(min_step, ahead + TRAVERSE_MAX_LEAD / perim)
            plan.path_phase = near if ahead >= min_step else (plan.path_phase + s.directions[k] * step_on) % 1.0
            look = plan.path_phase + s.directions[k] * 0.006 / perim
            p, n = self._region_point(i, region, look, offset, 0.0)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = matrix_to_axis_angle(self._tool_rotation(n, i).unsqueeze(0))[0]
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
            a[I_FORCE], a[I_FEED] = self._force(st, s.force), v
            if "chatter" in self.faults:
                lo, hi = st["force_band"]
                a[I_FORCE] = hi if int(plan.t / self.dt) // 2 % 2 else lo
            loops = 1.2 if "slow_feed" in self.faults else s.loops
            if plan.travelled >= loops * perim:
                plan.phase = prefix + "lift"
        elif step == "lift":
            p, n = self._region_point(i, region, plan.path_phase, offset, 0.05)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = matrix_to_axis_angle(self._tool_rotation(n, i).unsqueeze(0))[0]
            if torch.linalg.norm(tcp - p) < 0.01:
                if k == 0:
                    plan.phase = "ci_approach"
                else:
                    plan.phase = "grasp_release"
                self._pause(plan)

    def _grasp(self, i: int, a: torch.Tensor) -> None:
        env, plan = self.env, self.plans[i]
        a[SL_P_RIGHT] = env._retract_point()[0]
        left_tcp = env.left.tcp.pose.p[i].cpu()
        vac = env.vacuum.pose.p[i].cpu()
        vc = env.cfg["vacuum"]
        handle = vac + torch.tensor([0.0, 0.0, vc["body_size"][2] + 0.5 * vc["handle_size"][2]])
        step = plan.phase[len("grasp_"):]
        if step == "release":
            target = self._pad_point(i, 0.08)
            a[SL_P_LEFT] = target
            a[I_GRIP] = -1.0
            if torch.linalg.norm(left_tcp - target) < 0.015:
                plan.phase = "grasp_above"
        elif step == "above":
            target = handle + torch.tensor([0.0, 0.0, 0.08])
            a[SL_P_LEFT], a[I_GRIP] = target, -1.0
            if torch.linalg.norm(left_tcp - target) < 0.008:
                plan.phase = "grasp_down"
        elif step == "down":
            target = handle + torch.tensor([0.0, 0.0, 0.005])
            a[SL_P_LEFT], a[I_GRIP] = target, -1.0
            if torch.linalg.norm(left_tcp - target) < 0.005:
                plan.phase = "grasp_close"
                plan.t_close = 0.0
        elif step == "close":
            a[SL_P_LEFT], a[I_GRIP] = handle + torch.tensor([0.0, 0.0, 0.005]), 1.0
            plan.t_close += self.dt
            if plan.t_close > 0.6:
                plan.phase = "grasp_lift"
                plan.grasp_offset = left_tcp - vac
        elif step == "lift":
            target = handle + torch.tensor([0.0, 0.0, 0.15])
            a[SL_P_LEFT], a[I_GRIP] = target, 1.0
            plan.t_close += self.dt
            cleaning_early = "clean_first" in self.faults and plan.t_close > 1.6
            if int(env.tracker.stage[i]) >= 4 or cleaning_early:
                plan.phase = "clean_move"
                plan.clean_idx = 0
                plan.grasp_offset = left_tcp - vac

    def _clean(self, i: int, a: torch.Tensor) -> None:
        env, plan = self.env, self.plans[i]
        a[SL_P_RIGHT] = env._retract_point()[0]
        a[I_GRIP] = 1.0
        regions = list(env.regions.values())
        left_tcp = env.left.tcp.pose.p[i].cpu()
        if plan.clean_idx >= len(regions):
            a[SL_P_LEFT] = left_tcp
            return
        region = regions[plan.clean_idx]
        st = self.polish_stages[plan.clean_idx]
        offset = 0.5 * (st["band"][0] + st["band"][1])
        height = 0.012
        step = plan.phase[len("clean_"):]
        if step == "move":
            p, _ = self._region_point(i, region, 0.0, offset, 0.06)
            a[SL_P_LEFT] = p + plan.grasp_offset
            if torch.linalg.norm(left_tcp - a[SL_P_LEFT]) < 0.01:
                plan.phase = "clean_sweep"
                plan.clean_phase = 0.0
        elif step == "sweep":
            perim = region.geometry.perimeter(offset)
            plan.clean_phase += 0.06 * self.dt / perim
            p, _ = self._region_point(i, region, plan.clean_phase + 0.01 / perim, offset, height)
            a[SL_P_LEFT] = p + plan.grasp_offset
            a[I_VACUUM] = 1.0
            if plan.clean_phase >= 1.05:
                plan.clean_idx += 1
                plan.phase = "clean_move"
