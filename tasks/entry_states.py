"""Entry states for the harness (mixed into ``PolishingTaskEnv``): ``prompt_stage`` and
``skip_to_stage``, and the teleports they build a stage's entry configuration with.

The paper prompts methods that cannot transition, and its ablation runs simplified workflows;
both need the scene put where a passed previous stage leaves it. Each stage object builds its
own entry (``enter``, :mod:`.stage_kinds`); the helpers here put a TCP somewhere by IK at rest,
press the pad as a passed stabilisation leaves it, and retract the spindle arm. CPU backend, one
env.
"""

from __future__ import annotations

import torch
from mani_skill.utils.structs.pose import Pose

from .rotations import matrix_to_quat
from .stage_kinds import LEFT_DOWN, frame_with_z

ENTRY_IK_PASSES = 4


class EntryStates:
    """Prompting and skipping stages (uses the env's attributes)."""

    def prompt_stage(self, env_idx: torch.Tensor | None = None) -> None:
        """Advance ``env_idx`` (default all) to the entry state of their current stage.

        The paper prompts methods that cannot transition. Here the workflow already moved on when
        the previous stage ended, so the prompt marks the stage as reached by prompting, restarts
        its clock and accumulators, and moves the scene into the stage's entry configuration
        (CPU backend, one env): the stage object's ``enter`` (``tasks/stage_kinds.py``).
        """
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        mask[slice(None) if env_idx is None else env_idx] = True
        self.tracker.prompt(mask)
        self.acc[mask] = 0
        self.timers[mask] = 0
        if not mask.any() or self.tracker.workflow_done[mask].all():
            return
        if self.gpu_sim_enabled:
            raise NotImplementedError("prompt_stage entry states are built on the CPU backend only")
        self.stage_handlers[int(self.tracker.stage[0])].enter()
        self._sim_version += 1
        self.ref_ready[:] = False
        self._init_refs()

    def _press_pad(self) -> None:
        """Entry state that a successful stabilisation leaves: the closed gripper pressing the pad.

        The TCP is put ``entry_clearance`` above the pad top with its joint drives aimed
        ``entry_depth`` below it in press mode, then the physics settles for ``entry_settle_s``
        (no control step, no process) so the press force is in the stabilisation band when the
        policy takes over; ``support_force`` is measured over the last substeps."""
        pr = self.cfg["press"]
        top = self.to_world(self._pad_top.to(self.device))
        R = LEFT_DOWN.unsqueeze(0)
        self._teleport_tcp(0, top + torch.tensor([[0.0, 0.0, pr["entry_clearance"]]]), R, finger=0.0)
        arm, ik = self.left, self.arm_ik[0]
        target = Pose.create_from_pq(top - torch.tensor([[0.0, 0.0, pr["entry_depth"]]]) - arm.robot.pose.p,
                                     matrix_to_quat(R))
        q = arm.robot.get_qpos().clone()
        q[:, ik.arm_idx] = ik.solve(target)
        arm.robot.set_joint_drive_targets(q, joints=arm.robot.active_joints)
        self._set_press_mode(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        n = max(1, round(pr["entry_settle_s"] * self.cfg.sim_freq))
        for k in range(n):
            if k == n - 3:
                self.contacts.clear()
            self.scene.step()
            self.contacts.accumulate()
        self.support_force = torch.linalg.norm(self._support_vector(self.contacts.read()), dim=-1)
        self._sim_version += 1
        self._frame_cache = None

    def skip_to_stage(self, target: int, env_idx: torch.Tensor | None = None) -> None:
        """Jump ``env_idx`` (default all) over the stages before ``target`` without judging them
        (``info["skipped"]``) and build ``target``'s entry state as ``prompt_stage`` does; the
        harness uses this for the paper's simplified ablation workflows. ``target`` may be the
        number of stages (the rest of the workflow is skipped).

        The region of each jumped process stage is left as a passed stage leaves it
        (:meth:`~tasks.process_sim.SurfaceRegion.finish_as_passed`: worked, at the target Ra, a
        chamfer deburred and in band), so the observation's ``surface_finish`` reads it as done,
        as it would after that stage in the full workflow."""
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        mask[slice(None) if env_idx is None else env_idx] = True
        jumped = self.tracker.skip_to(mask, target)
        for h in self.stage_handlers:
            h.finish_skipped(jumped[:, h.index])
        self.acc[mask] = 0
        self.timers[mask] = 0
        if int(target) < len(self.cfg.stages):
            self.prompt_stage(env_idx)

    def _retract_point(self) -> torch.Tensor:
        """(1, 3) world point where the spindle arm waits out of the way (above its own base)."""
        return torch.tensor([self.cfg["layout"]["right_base"]]) + torch.tensor([[0.45, 0.0, 0.33]])

    def _retract_spindle(self) -> None:
        """Entry-state helper: the spindle arm's TCP at ``_retract_point``, tool axis down."""
        self._teleport_tcp(1, self._retract_point(), frame_with_z(torch.tensor([[0.0, 0.0, -1.0]])))

    def _teleport_tcp(self, arm: int, p_world: torch.Tensor, R_world: torch.Tensor, finger: float | None = None) -> None:
        """Put arm ``arm``'s TCP at p_world (1, 3) with rotation R_world (1, 3, 3) by IK, at rest.

        ``finger``: gripper finger joint position (m per finger) for the gripper arm; drive targets
        are set to the new configuration so the arm holds it until the next action.
        """
        agent, ik = self.agent.agents[arm], self.arm_ik[arm]
        robot = agent.robot
        base = robot.pose.p
        target = Pose.create_from_pq(p_world - base, matrix_to_quat(R_world))
        for _ in range(ENTRY_IK_PASSES):   # each IK pass starts from the last; far targets need a few
            q = robot.get_qpos().clone()
            q[:, ik.arm_idx] = ik.solve(target)
            if finger is not None:
                q[:, -2:] = finger
            robot.set_qpos(q)
        robot.set_qvel(torch.zeros_like(q))
        robot.set_joint_drive_targets(q, joints=robot.active_joints)
