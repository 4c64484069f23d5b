"""The inner-cavity task's stage kinds (``tasks/stage_kinds.py`` has the shared ones).

* :class:`TransportStage` (``transport``): the section carried from the stand to the fixture and
  left there, released by both arms, for ``hold_time``; successful within the fixture's tolerances.
* :class:`CavityStabiliseStage` (``stabilise``): the shared kind, with the inner task's entry state.
* :class:`ChamferStage` (``chamfer``) and :class:`BossStage` (``polish``): the rim chamfer (burrs
  first, then width) and the assembly boss's top (milling marks); both fail on a wall collision.
"""

from __future__ import annotations

import math

import torch

from .process_sim import ChamferRegion, SquareTopGeometry, SurfaceRegion, smooth_field
from .stage_kinds import (ENTRY_HOVER, GRIPPER_OPEN, LEFT_DOWN, N_SHARED_ACC, N_SHARED_TIMERS, ProcessStage,
                          StabiliseStage, StageKind)

ACC_WALL = N_SHARED_ACC          # accumulator slot: steps with a wall collision in the current stage
TIMER_REST = N_SHARED_TIMERS     # timer slot: section resting on the cradle, released (s)
ENTRY_ABOVE_PAD = 0.06           # m: open gripper above the pad at the stabilisation stage's entry


class TransportStage(StageKind):
    """Cooperative transport: complete when the section rests on the cradle released by both arms
    (``env.section_resting``, ``env.section_released``) for ``hold_time``."""

    def completion(self, mine, dt):
        env = self.env
        rested = self.hold_timer(TIMER_REST, env.section_resting & env.section_released, mine, dt)
        return rested >= self.st["hold_time"]

    def evaluate(self):
        env = self.env
        err, yaw, tilt = env.transport_error()
        placed = env.timers[:, TIMER_REST] >= self.st["hold_time"]
        within = env.within_fixture_tolerance()
        flags = {"transport_deviation": ~(placed & within)}
        raw = dict(transport_error=err, transport_yaw_error=yaw, transport_tilt=tilt)
        return placed & within, flags, raw


class CavityStabiliseStage(StabiliseStage):
    def enter(self):
        """The section on the fixture at its nominal pose, both arms released, the spindle retracted
        and the open gripper ``ENTRY_ABOVE_PAD`` above the pad."""
        env = self.env
        env.place_on_fixture()
        env._retract_spindle()
        above = env.to_world(env._pad_top.cpu()) + torch.tensor([[0.0, 0.0, ENTRY_ABOVE_PAD]])
        env._teleport_tcp(0, above, LEFT_DOWN.unsqueeze(0), finger=GRIPPER_OPEN)


class CavityProcessStage(ProcessStage):
    """A process stage inside the cavity: a ``wall_collision`` (two or more steps of a spindle-arm
    link on the walls) fails it, and its entry state has the section on the fixture."""

    def evaluate_extra(self, flags, raw):
        acc = self.env.acc
        flags["wall_collision"] = acc[:, ACC_WALL] >= 2
        raw["wall_collision_steps"] = acc[:, ACC_WALL].clone()

    def enter(self):
        """A section that is not on the fixture within its tolerances (the workflow was skipped, or
        the transport went wrong) is put there first."""
        env = self.env
        if not bool(env.within_fixture_tolerance()[0]):
            env.place_on_fixture()
        super().enter()


class ChamferStage(CavityProcessStage):
    """Chamfer refinement along the four bevels of the inner rim (``process_sim.ChamferRegion``)."""

    def build_region(self) -> SurfaceRegion:
        env, st = self.env, self.st
        return ChamferRegion("chamfer", env.chamfer_geom, tuple(st["band"]), st["cell_spacing"], st["n_points"],
                             env.num_envs, env.device, cells=env.chamfer_geom.cells(st["cell_spacing"]),
                             removal_gain=st["removal_gain"], width_per_um=st["width_per_um"])

    def init_region_extra(self, env_id, g):
        """Burr heights on a smooth field within ``burr_height`` and one initial width in ``initial_width``."""
        st, region, d = self.st, self.region, self.env.device
        m = region.num_cells
        lo, hi = st["burr_height"]
        field = smooth_field(region.uv[:, :2].cpu(), 1, g, wavelength=0.05)[0]
        burr = (lo + (hi - lo) * (0.5 + 0.35 * field)).clamp(lo, hi)
        w_lo, w_hi = st["initial_width"]
        width = w_lo + (w_hi - w_lo) * float(torch.rand(1, generator=g))
        idx = torch.as_tensor([int(env_id)], device=d)
        region.set_initial_edge(idx, burr.reshape(1, m).to(d), torch.full((1, m), width, device=d))

    def evaluate_extra(self, flags, raw):
        super().evaluate_extra(flags, raw)
        st, region = self.st, self.region
        w = region.width_points()
        burr = region.burr().max(1).values
        retained = (region.burr() > st["burr_limit"]).float().mean(1)
        lo, hi = st["width_band"]
        flags["burr_retained"] = retained > 1.0 - st["coverage_required"]
        flags["chamfer_insufficient"] = w.min(1).values < lo
        flags["over_polished"] = flags["over_polished"] | (w.max(1).values > hi)
        flags["non_uniform"] = w.std(1) > st["width_std_limit"]
        raw.update(burr_max=burr, chamfer_width_min=w.min(1).values, chamfer_width_max=w.max(1).values,
                   chamfer_width_std=w.std(1))

    def entry_point(self):
        geom = self.env.chamfer_geom
        return geom.point(0, -geom.span + 0.012, ENTRY_HOVER)


class BossStage(CavityProcessStage):
    """Assembly-surface polishing: a raster over the boss's square top, which starts with milling marks."""

    def build_region(self) -> SurfaceRegion:
        env, st = self.env, self.st
        return SurfaceRegion("boss", SquareTopGeometry((0.0, 0.0), env.cfg["section"]["boss_half"]), tuple(st["band"]),
                             env.cfg["process"]["cell_size"], st["n_points"], env.num_envs, env.device)

    def initial_ra(self, ra_mean, g):
        """The shared field times milling marks: periodic ridges across section x, random phase."""
        st = self.st
        ra = super().initial_ra(ra_mean, g)
        phase = float(torch.rand(1, generator=g)) * 2 * math.pi
        marks = torch.sin(2 * math.pi * self.region.uv[:, 0].cpu() / st["milling_mark_pitch"] + phase).abs()
        return ra * (1 + st["milling_mark_amplitude"] * (marks - 0.5))

    def entry_point(self):
        sec = self.env.cfg["section"]
        b = 0.6 * sec["boss_half"]
        return torch.tensor([[-b, -b, sec["boss_top"] + ENTRY_HOVER]]), torch.tensor([[0.0, 0.0, 1.0]])
