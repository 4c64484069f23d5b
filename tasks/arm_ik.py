"""Absolute TCP-pose inverse kinematics for one arm (targets in the robot root frame).

On the CPU backend this calls the articulation's pinocchio model directly and always uses the
damped-least-squares result, also when it has not converged, so an arm moves toward a target at the
edge of its workspace instead of freezing (ManiSkill's ``pd_ee_pose`` keeps the old joint target
on a failed solve). On the GPU backend it uses ManiSkill's batched solver.
"""

from __future__ import annotations

import torch
from mani_skill.agents.controllers.utils.kinematics import Kinematics
from mani_skill.utils.structs.pose import Pose


class ArmIK:
    """IK for the 7 arm joints of ``agent`` to its link ``ee_link_name``."""

    def __init__(self, agent, ee_link_name: str, arm_joint_names: list[str]):
        robot = agent.robot
        names = [j.name for j in robot.active_joints]
        self.arm_idx = torch.tensor([names.index(n) for n in arm_joint_names], device=robot.device)
        self.kin = Kinematics(agent.urdf_path, ee_link_name, robot, self.arm_idx)
        self.robot = robot

    def solve(self, target_at_base: Pose) -> torch.Tensor:
        """Joint targets (N, 7) reaching ``target_at_base`` (N poses, root frame) from the current qpos."""
        q = self.robot.get_qpos()
        if self.kin.use_gpu_ik:
            out = self.kin.compute_ik(target_at_base, q)
            return q[:, self.arm_idx] if out is None else out
        k = self.kin
        q0 = q[:, k.pmodel_active_joint_indices].cpu().numpy()[0]
        result, self.last_success, self.last_error = k.pmodel.compute_inverse_kinematics(
            k.end_link_idx, target_at_base.sp, initial_qpos=q0, active_qmask=k.qmask, max_iterations=40)
        return torch.as_tensor(result[k.pmodel_controlled_joint_indices], dtype=torch.float32,
                               device=q.device).unsqueeze(0)
