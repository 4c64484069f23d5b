"""Scripted expert for InnerCavityFinishing-v1: the paper's "Human" row for the inner-cavity task.

Per-env state machines acting through the action interface; they may read privileged scene state
(section, fixture and lug poses, chamfer geometry, support force), as an operator sees the scene.
Human-like variation per episode from the expert's seed: force preference (per process stage)
inside the feasible band, feed from the nominal law with an error and slow drift, chamfer start
edge and direction, raster direction, support force, short pauses, transport speed.

One module, over 400 lines, because it is one expert: one state machine whose phases hand the
scene from stage to stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .expert_common import PAD_HOVER, PlanBase, ScriptedExpert
from .stage_kinds import LEFT_DOWN
from .process_controller import (I_FEED, I_FORCE, I_GRIP, I_OMEGA, I_SPINDLE, SL_P_LEFT, SL_P_RIGHT, SL_R_LEFT,
                                 SL_R_RIGHT)
from .robots import HEAD_THICKNESS
from .rotations import matrix_to_axis_angle, quat_to_matrix

LUG_GAP = 0.004            # m: disc top below the lug plate while sliding in
LUG_ENTRY = 0.035          # m: disc centre outside the lug's open end before sliding in
LUG_SEAT = 0.015           # m: disc centre from the slot's closed end when seated (spindle body clear of the wall)
LIFT = 0.03                # m the section is lifted during transport
LOAD_COMP = 0.005          # m: the right target leads the left one (head spring under the lug's load)
PLACE_SPEED = 0.02         # m/s for the final lowering
CHAMFER_MARGIN = 0.007     # m: disc path ends this far inside each edge's cell span
CHAMFER_END_DWELL = 0.4    # s the disc stays at each edge end before lifting (takes the burr off there)
BEVEL_APPROACH = 0.03      # m off the bevel before descending
BEVEL_DOWNSLOPE = 0.003   # m: disc centre below the bevel centre line (its back rim clears the rim top)
TRANSFER_HEIGHT = 0.07     # m above the rim where the spindle turns between chamfer edges
SPIN_SIGN = -1.0           # tool spin per radian of last-joint angle that brings that joint back toward 0
SPIN_STEP = 0.5            # rad: at most this much spin correction per command
SUPPORT_YAW = 0.0          # rad: gripper yaw (about world z, from LEFT_DOWN) while pressing the pad
RASTER_LINES = (-0.013, 0.0, 0.013)   # m, boss raster line offsets (section y)
RASTER_HALF = 0.016        # m, disc centre x range on each line
WALL_HIT_OVERSHOOT = 0.03  # m past the raster line ends under the ``wall_hit`` fault
MISPLACE_OFFSET = 0.015    # m of placement error under the ``misplace`` fault
LEFT_GRIP_HEIGHT = 0.0     # m: gripper TCP relative to the handle centre


@dataclass
class InnerStyle:
    """One episode's human-like choices (units: N, m/s, s)."""

    force: float
    chamfer_force: float
    feed_error: float
    drift_amp: float
    drift_period: float
    support_force: float
    pauses: tuple[float, ...]
    chamfer_start: int
    chamfer_dir: int
    raster_dir: int
    carry_speed: float

    @staticmethod
    def draw(rng: np.random.Generator, polish_band, chamfer_band) -> "InnerStyle":
        lo, hi = polish_band
        clo, chi = chamfer_band
        return InnerStyle(
            force=float(rng.uniform(lo + 0.3 * (hi - lo), lo + 0.5 * (hi - lo))),
            chamfer_force=float(rng.uniform(clo + 0.2 * (chi - clo), clo + 0.35 * (chi - clo))),
            feed_error=float(rng.uniform(-0.05, 0.05)),
            drift_amp=float(rng.uniform(0.0, 0.05)),
            drift_period=float(rng.uniform(4.0, 9.0)),
            support_force=float(rng.uniform(9.0, 16.0)),
            pauses=tuple(float(x) for x in rng.uniform(0.0, 0.5, size=6)),
            chamfer_start=int(rng.integers(0, 4)),
            chamfer_dir=int(rng.choice([-1, 1])),
            raster_dir=int(rng.choice([-1, 1])),
            carry_speed=float(rng.uniform(0.05, 0.07)),
        )


@dataclass
class _Plan(PlanBase):
    phase: str = "t_reach"
    t_phase: float = 0.0
    grip_left: torch.Tensor | None = None     # left TCP in the section frame at the grasp
    carry_from: torch.Tensor | None = None    # section pose at lift start: [x, y, z, yaw]
    carry_s: float = 0.0                      # m travelled along the carry path
    edge_count: int = 0
    edge_t: float = 0.0
    line: int = 0
    on_line: bool = False
    line_x: float = 0.0
    stage_force: float = 0.0
    extra: dict = field(default_factory=dict)


FAULTS = {
    "no_stabilisation": "never presses the pad; polishes once the stabilisation stage has ended",
    "slow_feed": "feeds at 0.4x the iso-roughness feed (off the curve) in both process stages",
    "wall_hit": "overshoots the raster line ends by 3 cm into the cavity wall",
    "misplace": "puts the section down 1.5 cm off the fixture centre",
    "chamfer_skip": "refines only two of the four chamfer edges",
    "boss_first": "polishes the boss before refining the chamfer",
}


def _yaw_of(q: torch.Tensor) -> float:
    R = quat_to_matrix(q.unsqueeze(0))[0]
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def _rz(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class InnerExpert(ScriptedExpert):
    """State-machine expert for the unwrapped InnerCavityFinishingEnv; ``seed`` drives the style."""

    FAULTS = FAULTS

    def __init__(self, env, seed: int = 0, faults: tuple[str, ...] = (), process_override=None):
        stages = {s.kind: s for s in env.cfg.stages}
        self.chamfer_st, self.boss_st = stages["chamfer"], stages["polish"]
        super().__init__(env, seed, faults, process_override)

    def _new_plan(self, rng):
        return _Plan(InnerStyle.draw(rng, tuple(self.boss_st["force_band"]), tuple(self.chamfer_st["force_band"])))

    def _entry_phase(self, i: int, stage: int) -> str:
        kind = self.env.cfg.stages[stage].kind
        if kind == "chamfer":
            self.plans[i].edge_count = 0
            return "ch_transfer"
        return {"transport": "t_reach", "stabilise": "stab_approach", "polish": "bo_approach"}[kind]

    # ------------------------------------------------------------------ frames
    def _before_act(self) -> None:
        env = self.env
        sp = env.section_body.pose
        self._sec_R, self._sec_p = quat_to_matrix(sp.q).cpu(), sp.p.cpu()
        target = env.fixture_target()   # the cradle's rest pose: process targets do not chase its vibration
        self._fix_R, self._fix_p = quat_to_matrix(target.q).cpu(), target.p.cpu()
        self._fix_p[:, 2] -= env.mount.get_qpos()[:, 0].cpu()

    def _sec_point(self, i: int, p_local) -> torch.Tensor:
        return self._sec_R[i] @ torch.as_tensor(p_local, dtype=torch.float32) + self._sec_p[i]

    def _fix_point(self, i: int, p_local) -> torch.Tensor:
        return self._fix_R[i] @ torch.as_tensor(p_local, dtype=torch.float32) + self._fix_p[i]

    def _left_rot(self, yaw: float) -> torch.Tensor:
        return matrix_to_axis_angle((_rz(yaw) @ LEFT_DOWN).unsqueeze(0))[0]

    def _down(self, i: int) -> torch.Tensor:
        return matrix_to_axis_angle(self._tool_rotation(torch.tensor([0.0, 0.0, 1.0]), i).unsqueeze(0))[0]

    # ------------------------------------------------------------------ main
    def _act_one(self, i: int) -> torch.Tensor:
        env, plan, dt = self.env, self.plans[i], self.dt
        a = torch.zeros(18)
        left_tcp = env.left.tcp.pose.p[i].cpu()
        a[SL_P_LEFT] = left_tcp
        a[SL_R_LEFT] = matrix_to_axis_angle(env.controller.ref_rot[i, 0].cpu().unsqueeze(0))[0]
        a[SL_P_RIGHT] = env.controller.ref_pos[i, 1].cpu()
        a[SL_R_RIGHT] = matrix_to_axis_angle(env.controller.ref_rot[i, 1].cpu().unsqueeze(0))[0]
        plan.t += dt
        plan.t_phase += dt
        if plan.pause_left > 0:
            plan.pause_left -= dt
            self._keep_support(i, a)
            return a
        if plan.phase.startswith("t_"):
            self._transport(i, a)
        else:
            self._stabilise(i, a)
            if plan.phase.startswith("ch_"):
                self._chamfer(i, a)
            elif plan.phase.startswith("bo_"):
                self._boss(i, a)
            elif plan.phase == "wait":
                self._wait(i, a)
        return a

    def _go(self, plan: _Plan, phase: str, pause: bool = False) -> None:
        plan.phase, plan.t_phase = phase, 0.0
        if pause:
            self._pause(plan)

    # ------------------------------------------------------------------ transport
    def _lug_point(self, i: int, y: float, gap: float) -> torch.Tensor:
        """World disc-face target with the disc top ``gap`` below the lug plate, at section y."""
        sec = self.env.cfg["section"]
        z = sec["lug_z"][0] - HEAD_THICKNESS - gap
        return self._sec_point(i, [0.0, y, z])

    def _transport(self, i: int, a: torch.Tensor) -> None:
        env, plan = self.env, self.plans[i]
        sec = env.cfg["section"]
        left_tcp = env.left.tcp.pose.p[i].cpu()
        right = env.controller.ref_pos[i, 1].cpu()
        handle = self._sec_point(i, sec["handle_center"]) + torch.tensor([0.0, 0.0, LEFT_GRIP_HEIGHT])
        yaw = _yaw_of(env.section_body.pose.q[i].cpu())
        seat_y = sec["lug_slot_end"] - LUG_SEAT
        open_y = sec["lug_y"][0] - LUG_ENTRY
        a[SL_R_RIGHT] = self._down(i)
        step = plan.phase[2:]
        if step == "reach":
            a[SL_P_LEFT], a[SL_R_LEFT], a[I_GRIP] = handle + torch.tensor([0.0, 0.0, 0.08]), self._left_rot(yaw), -1.0
            a[SL_P_RIGHT] = self._lug_point(i, open_y, LUG_GAP)
            if torch.linalg.norm(left_tcp - a[SL_P_LEFT]) < 0.008 and torch.linalg.norm(right - a[SL_P_RIGHT]) < 0.004:
                self._go(plan, "t_engage")
        elif step == "engage":
            a[SL_P_LEFT], a[SL_R_LEFT], a[I_GRIP] = handle, self._left_rot(yaw), -1.0
            a[SL_P_RIGHT] = self._lug_point(i, seat_y, LUG_GAP)
            if torch.linalg.norm(left_tcp - handle) < 0.005 and torch.linalg.norm(right - a[SL_P_RIGHT]) < 0.003:
                self._go(plan, "t_close")
        elif step == "close":
            a[SL_P_LEFT], a[SL_R_LEFT], a[I_GRIP] = handle, self._left_rot(yaw), 1.0
            a[SL_P_RIGHT] = self._lug_point(i, seat_y, -0.001)
            if plan.t_phase > 0.8:
                plan.grip_left = self._sec_R[i].T @ (left_tcp - self._sec_p[i])
                plan.carry_from = torch.tensor([*self._sec_p[i].tolist(), yaw])
                plan.carry_s = 0.0
                self._go(plan, "t_carry")
        elif step in ("carry", "lower"):
            pose = self._carry_pose(i, plan, step)
            R = _rz(float(pose[3]))
            a[SL_P_LEFT] = R @ plan.grip_left + pose[:3]
            a[SL_R_LEFT], a[I_GRIP] = self._left_rot(float(pose[3])), 1.0
            seat = torch.tensor([0.0, seat_y, sec["lug_z"][0] - HEAD_THICKNESS + LOAD_COMP])
            a[SL_P_RIGHT] = R @ seat + pose[:3]
        elif step == "release":
            a[SL_P_LEFT], a[I_GRIP] = left_tcp, -1.0
            a[SL_P_RIGHT] = self._lug_point(i, seat_y, 0.010)
            if plan.t_phase > 0.6:
                self._go(plan, "t_exit")
        elif step == "exit":
            a[SL_P_LEFT], a[I_GRIP] = handle + torch.tensor([0.0, 0.0, 0.06]), -1.0
            a[SL_P_RIGHT] = self._lug_point(i, open_y, 0.010)
            if torch.linalg.norm(right - a[SL_P_RIGHT]) < 0.005:
                self._go(plan, "t_clear")
        elif step == "clear":   # straight up, out of the lug's way, before anything crosses the walls
            a[SL_P_LEFT], a[I_GRIP] = handle + torch.tensor([0.0, 0.0, 0.06]), -1.0
            a[SL_P_RIGHT] = self._lug_point(i, open_y, 0.010) + torch.tensor([0.0, 0.0, 0.10])
            if torch.linalg.norm(right - a[SL_P_RIGHT]) < 0.01:
                self._go(plan, "stab_approach", pause=True)

    def _carry_pose(self, i: int, plan: _Plan, step: str) -> torch.Tensor:
        """Target section pose [x, y, z, yaw] along lift -> carry -> lower, advanced at the style's speed."""
        s, start = plan.style, plan.carry_from
        goal = self._fix_p[i].clone()
        if "misplace" in self.faults:
            goal[0] += MISPLACE_OFFSET
        goal_yaw = math.atan2(float(self._fix_R[i, 1, 0]), float(self._fix_R[i, 0, 0]))
        up = start[:3] + torch.tensor([0.0, 0.0, LIFT])
        over = torch.cat([goal[:2], up[2:3]])
        d_lift, d_move = LIFT, float(torch.linalg.norm(over - up))
        d_low = float(over[2] - goal[2])
        speed = s.carry_speed if plan.carry_s < d_lift + d_move else PLACE_SPEED
        plan.carry_s += speed * self.dt
        u = plan.carry_s
        if u <= d_lift:
            p, yaw = start[:3] + (up - start[:3]) * (u / d_lift), float(start[3])
        elif u <= d_lift + d_move:
            f = (u - d_lift) / max(d_move, 1e-9)
            p, yaw = up + (over - up) * f, float(start[3]) + (goal_yaw - float(start[3])) * f
        else:
            f = min((u - d_lift - d_move) / max(d_low, 1e-9), 1.0)
            p, yaw = over + (goal - over) * f, goal_yaw
            if f >= 1.0 and plan.phase == "t_carry":
                self._go(plan, "t_lower")
            if plan.phase == "t_lower" and (bool(self.env.section_resting[i]) or plan.t_phase > 1.5):
                self._go(plan, "t_release")
        return torch.tensor([*p.tolist(), yaw])

    # ------------------------------------------------------------------ stabilisation
    def _pad_point(self, i: int, lift: float) -> torch.Tensor:
        sec = self.env.cfg["section"]
        return self._fix_point(i, [*sec["pad_center"], sec["pad_top"] + lift])

    def _keep_support(self, i: int, a: torch.Tensor) -> None:
        plan = self.plans[i]
        if plan.phase.startswith(("stab_press", "ch_", "bo_", "wait")) and "no_stabilisation" not in self.faults:
            a[SL_P_LEFT], a[I_GRIP] = self._pad_point(i, plan.left_z_offset), 1.0
            a[SL_R_LEFT] = self._left_rot(SUPPORT_YAW)

    def _stabilise(self, i: int, a: torch.Tensor) -> None:
        env, plan = self.env, self.plans[i]
        stage = int(env.tracker.stage[i])
        if "no_stabilisation" in self.faults:
            a[SL_P_LEFT] = self._pad_point(i, 0.10)
            if plan.phase.startswith("stab") and stage >= 2:
                self._go(plan, "bo_approach" if "boss_first" in self.faults else "ch_transfer")
            elif plan.phase.startswith("stab"):
                self._wait(i, a)
            return
        left_tcp = env.left.tcp.pose.p[i].cpu()
        a[SL_R_LEFT] = self._left_rot(SUPPORT_YAW)
        a[I_GRIP] = 1.0
        if plan.phase == "stab_approach":
            a[SL_P_LEFT] = self._pad_point(i, PAD_HOVER)
            self._wait(i, a)
            if torch.linalg.norm(left_tcp - a[SL_P_LEFT]) < 0.01:
                plan.phase, plan.left_z_offset, plan.support_filt = "stab_press", PAD_HOVER, 0.0
            return
        self._support_loop(plan, float(env.support_force[i]))
        a[SL_P_LEFT] = self._pad_point(i, plan.left_z_offset)
        if plan.phase == "stab_press":
            self._wait(i, a)
            if stage >= 2:
                self._go(plan, "bo_approach" if "boss_first" in self.faults else "ch_transfer", pause=True)

    def _wait(self, i: int, a: torch.Tensor) -> None:
        """Spindle parked above the cavity centre, tool down."""
        sec = self.env.cfg["section"]
        a[SL_P_RIGHT] = self._fix_point(i, [0.0, 0.0, sec["wall_top"] + 0.06])
        a[SL_R_RIGHT] = self._down(i)

    # ------------------------------------------------------------------ chamfer
    def _edge(self, plan: _Plan) -> int:
        return (plan.style.chamfer_start + plan.style.chamfer_dir * plan.edge_count) % 4

    def _bevel_target(self, i: int, edge: int, t: float, lift: float) -> tuple[torch.Tensor, torch.Tensor]:
        geom = self.env.chamfer_geom
        p, n = geom.point(edge, t, lift)
        down = torch.linalg.cross(n[0], geom.directions[edge])   # in the bevel plane, toward the cavity
        if float(down[2]) > 0:
            down = -down
        return self._fix_point(i, p[0] + BEVEL_DOWNSLOPE * down), self._fix_R[i] @ n[0]

    def _process_cmd(self, a: torch.Tensor, plan: _Plan, st, force: float) -> None:
        """Spindle on at the stage's speed, the stage's force (``force`` unless overridden) and feed."""
        a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
        a[I_FORCE], a[I_FEED] = self._force(st, force), self._feed(plan, st, force)

    def _bevel_rotation(self, i: int, edge: int, n_w: torch.Tensor) -> torch.Tensor:
        """Axis-angle (3,) of the tool frame on a bevel: z into the surface; the free spin about z
        turns the wrist's last joint back toward the middle of its range (a spinning disc is
        symmetric, so an operator keeps the wrist comfortable)."""
        R = self._tool_rotation(n_w, i)
        q7 = float(self.env.right.robot.get_qpos()[i, 6])
        spin = SPIN_SIGN * max(min(q7, SPIN_STEP), -SPIN_STEP)
        c, s_ = math.cos(spin), math.sin(spin)
        x, y = R[:, 0], R[:, 1]
        R = torch.stack([c * x + s_ * y, -s_ * x + c * y, R[:, 2]], dim=1)
        return matrix_to_axis_angle(R.unsqueeze(0))[0]

    def _chamfer(self, i: int, a: torch.Tensor) -> None:
        env, plan, s = self.env, self.plans[i], self.plans[i].style
        st = self.chamfer_st
        geom = env.chamfer_geom
        edges = 2 if "chamfer_skip" in self.faults else 4
        t_end = geom.span - CHAMFER_MARGIN
        edge = self._edge(plan)
        direction = 1.0
        right = env.controller.ref_pos[i, 1].cpu()
        step = plan.phase[3:]
        sec = env.cfg["section"]
        if step == "transfer":   # above the cavity centre, then turn toward the next edge there
            _, n = self._bevel_target(i, edge, -t_end, BEVEL_APPROACH)
            p = self._fix_point(i, [0.0, 0.0, sec["wall_top"] + TRANSFER_HEIGHT])
            a[SL_P_RIGHT] = p
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)   # the spindle keeps running between edges
            if torch.linalg.norm(right - p) < 0.01:
                a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
                R_now = env.controller.ref_rot[i, 1].cpu()
                if float((R_now[:, 2] * -n).sum()) > math.cos(0.03):
                    self._go(plan, "ch_approach")
        elif step == "approach":
            plan.edge_t = -t_end * direction
            p, n = self._bevel_target(i, edge, plan.edge_t, BEVEL_APPROACH)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
            R_now = env.controller.ref_rot[i, 1].cpu()
            aligned = float((R_now[:, 2] * -n).sum()) > math.cos(0.03)
            if torch.linalg.norm(right - p) < 0.004 and aligned:
                self._go(plan, "ch_descend")
        elif step == "descend":
            p, n = self._bevel_target(i, edge, plan.edge_t, 0.0)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
            self._process_cmd(a, plan, st, s.chamfer_force)
            if float(env.force_meas[i]) > 0.6 * self._force(st, s.chamfer_force):
                self._go(plan, "ch_traverse")
        elif step == "traverse":
            v = self._feed(plan, st, s.chamfer_force)
            local = self._fix_R[i].T @ (right - self._fix_p[i])
            # the tool's progress along the edge, never falling back (a chunk error must not
            # send the disc back over a finished stretch)
            plan.edge_t = max(plan.edge_t, float(((local - geom.centers[edge]) * geom.directions[edge]).sum()))
            look = min(plan.edge_t + 0.006, t_end)
            p, n = self._bevel_target(i, edge, look, 0.0)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
            self._process_cmd(a, plan, st, s.chamfer_force)
            a[I_FEED] = v
            if plan.edge_t >= t_end - 0.001:
                self._go(plan, "ch_dwell")
        elif step == "dwell":
            p, n = self._bevel_target(i, edge, t_end, 0.0)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
            self._process_cmd(a, plan, st, s.chamfer_force)
            if plan.t_phase >= CHAMFER_END_DWELL:
                self._go(plan, "ch_lift")
        elif step == "lift":
            p, n = self._bevel_target(i, edge, plan.edge_t, BEVEL_APPROACH)
            a[SL_P_RIGHT] = p
            a[SL_R_RIGHT] = self._bevel_rotation(i, edge, n)
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
            if torch.linalg.norm(right - p) < 0.006:
                plan.edge_count += 1
                if plan.edge_count < edges:
                    self._go(plan, "ch_transfer")
                elif "boss_first" in self.faults:
                    self._go(plan, "wait")
                else:
                    self._go(plan, "bo_approach", pause=True)

    # ------------------------------------------------------------------ boss
    def _boss_point(self, i: int, x: float, y: float, lift: float) -> torch.Tensor:
        sec = self.env.cfg["section"]
        return self._fix_point(i, [x, y, sec["boss_top"] + lift])

    def _boss(self, i: int, a: torch.Tensor) -> None:
        env, plan, s = self.env, self.plans[i], self.plans[i].style
        st = self.boss_st
        half = RASTER_HALF + (WALL_HIT_OVERSHOOT if "wall_hit" in self.faults else 0.0)
        right = env.controller.ref_pos[i, 1].cpu()
        a[SL_R_RIGHT] = self._down(i)
        lines = RASTER_LINES if s.raster_dir > 0 else tuple(reversed(RASTER_LINES))
        step = plan.phase[3:]
        x_dir = 1.0 if plan.line % 2 == 0 else -1.0
        if step == "approach":   # the first line starts where it should (wall_hit overshoots its ends only)
            plan.line, plan.on_line = 0, False
            p = self._boss_point(i, -RASTER_HALF, lines[0], 0.03)
            a[SL_P_RIGHT] = p
            a[I_SPINDLE], a[I_OMEGA] = 1.0, self._rpm(st)
            if torch.linalg.norm(right - p) < 0.004:
                self._go(plan, "bo_descend")
        elif step == "descend":
            a[SL_P_RIGHT] = self._boss_point(i, -RASTER_HALF, lines[0], 0.0)
            self._process_cmd(a, plan, st, s.force)
            if float(env.force_meas[i]) > 0.6 * self._force(st, s.force):
                self._go(plan, "bo_traverse")
        elif step == "traverse":
            local = self._fix_R[i].T @ (right - self._fix_p[i])
            y = lines[plan.line]
            end = x_dir * half
            plan.on_line |= abs(float(local[1]) - y) <= 0.002   # once on the line, run it to its end
            p = self._boss_point(i, end if plan.on_line else -end, y, 0.0)
            a[SL_P_RIGHT] = p
            self._process_cmd(a, plan, st, s.force)
            if plan.on_line and x_dir * float(local[0]) >= half - 0.001:
                plan.line += 1
                plan.on_line = False
                if plan.line >= len(lines):
                    self._go(plan, "bo_lift")
        elif step == "lift":
            p = self._boss_point(i, float((self._fix_R[i].T @ (right - self._fix_p[i]))[0]), lines[-1], 0.05)
            a[SL_P_RIGHT] = p
            if torch.linalg.norm(right - p) < 0.006:
                self._go(plan, "ch_transfer" if "boss_first" in self.faults and plan.edge_count == 0 else "wait")
