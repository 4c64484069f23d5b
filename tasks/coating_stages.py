"""The coating task's stage kinds (``tasks/stage_kinds.py`` has the shared ones).

* :class:`HoleBandStage` (``polish``): the band of coating around a hole in the curved panel.
* :class:`GraspStage` (``grasp``): the gripper holds the vacuum lifted off its holder for ``hold_time``.
* :class:`CleanStage` (``clean``): the vacuum takes the polishing dust off the regions until at most
  ``residual_dust`` of what polishing made is left.
"""

from __future__ import annotations

import torch
from mani_skill.utils.structs.pose import Pose

from . import cabin_scene
from .process_sim import HoleBandGeometry, SurfaceRegion
from .stage_kinds import ENTRY_HOVER, GRIPPER_OPEN, LEFT_DOWN, N_SHARED_TIMERS, ProcessStage, StageKind

ENTRY_ABOVE_HANDLE = 0.08  # m: open gripper above the vacuum handle at the grasping stage's entry
ENTRY_CLEAN_HEIGHT = 0.08  # m: vacuum bottom above the first region at the cleaning stage's entry
HANDLE_GRIP_OFFSET = 0.005 # m: TCP above the handle centre when holding it
TIMER_LIFTED = N_SHARED_TIMERS   # timer slot: vacuum lifted and grasped (s)


class HoleBandStage(ProcessStage):
    """Polishing the coating band around the panel's square or circular hole (``region``)."""

    def build_region(self) -> SurfaceRegion:
        env, st = self.env, self.st
        panel, shape = env.cfg["panel"], st["region"]
        geom = HoleBandGeometry(shape, tuple(panel[f"{shape}_center"]),
                                panel["square_side"] if shape == "square" else panel["circle_radius"])
        return SurfaceRegion(shape, geom, tuple(st["band"]), env.cfg["process"]["cell_size"], st["n_points"],
                             env.num_envs, env.device)

    def entry_point(self):
        """The middle of the band on the hole's near edge, ``ENTRY_HOVER`` off the panel."""
        st = self.st
        mid = 0.5 * (st["band"][0] + st["band"][1])
        return cabin_scene.surface_point(self.region.geometry.offset_point(torch.zeros(1), mid),
                                         self.env.cfg["panel"]["radius"], ENTRY_HOVER)


class GraspStage(StageKind):
    """Vacuum grasping: held by both fingers and lifted clear of the holder (``env.vacuum_lifted``)."""

    def completion(self, mine, dt):
        return self.hold_timer(TIMER_LIFTED, self.env.vacuum_lifted, mine, dt) >= self.st["hold_time"]

    def evaluate(self):
        success = self.env.timers[:, TIMER_LIFTED] >= self.st["hold_time"]
        return success, {"grasp_failed": ~success}, {}

    def enter(self):
        """The spindle arm retracted, the open gripper ``ENTRY_ABOVE_HANDLE`` above the vacuum handle."""
        env = self.env
        env._retract_spindle()
        env._teleport_tcp(0, env.handle_point() + torch.tensor([[0.0, 0.0, ENTRY_ABOVE_HANDLE]]), LEFT_DOWN.unsqueeze(0),
                          finger=GRIPPER_OPEN)


class CleanStage(StageKind):
    """Vacuum cleaning: complete (and successful) once polishing made dust and at most
    ``residual_dust`` of it is left on the regions."""

    def _clean(self, fraction: torch.Tensor) -> torch.Tensor:
        """(N,) polishing made dust and at most ``residual_dust`` of it is left (``fraction``: (N,))."""
        return (self.env.dust_made() > 0) & (fraction <= self.st["residual_dust"])

    def completion(self, mine, dt):
        return self._clean(self.env.dust_fraction())

    def evaluate(self):
        fraction = self.env.dust_fraction()
        success = self._clean(fraction)
        return success, {"dust_left": ~success}, {"dust_fraction": fraction}

    def enter(self):
        """The spindle arm retracted, the vacuum held in the closed gripper ``ENTRY_CLEAN_HEIGHT``
        above the first region, and nominal dust (1 unit per cell) on the regions if polishing
        produced none."""
        env = self.env
        env._retract_spindle()
        first = next(iter(env.regions.values()))
        p_c, _ = cabin_scene.surface_point(first.geometry.offset_point(torch.zeros(1), 0.015), env.cfg["panel"]["radius"],
                                           ENTRY_CLEAN_HEIGHT)
        vac_p = env.to_world(p_c)
        grip = vac_p + torch.tensor([[0.0, 0.0, env.handle_height() + HANDLE_GRIP_OFFSET]])
        env._teleport_tcp(0, grip, LEFT_DOWN.unsqueeze(0), finger=0.5 * env.cfg["vacuum"]["handle_size"][0])
        env.vacuum.set_pose(Pose.create_from_pq(vac_p, torch.tensor([[1.0, 0.0, 0.0, 0.0]])))
        env.vacuum.set_linear_velocity(torch.zeros(1, 3))
        env.vacuum.set_angular_velocity(torch.zeros(1, 3))
        if float(env.dust_made()[0]) == 0.0:
            for region in env.regions.values():
                region.dust[:] = 1.0
                region.dust_made[:] = 1.0
