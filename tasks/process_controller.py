"""The process controller: turns the paper's flat action a_t into EE pose targets for two arms.

Action layout (N, 18), world frame, SI units:
    [0:3] p_left  (m)      [3:6] p_right (m)      [6:9] r_left (axis-angle, rad)   [9:12] r_right
    [12] omega (rpm)       [13] v feed (m/s)      [14] F normal force (N)
    [15:18] u tool modes: spindle on, gripper close, vacuum on   (> 0 means on / close)
Behaviour per control step (dt):
* Both pose references move toward their targets at most ``approach_speed`` (m/s) and
  ``rot_speed`` (rad/s). On the spindle arm in process mode (spindle on and F >= 0.5 N) the motion
  perpendicular to the tool axis is limited to the feed ``v`` instead, and the reference along the
  tool axis is pushed past the target by the active contact flange's mid-stroke (``flange_mid``)
  plus an integral admittance correction from the measured force. In process mode the flange
  (the spindle head's actuator, as on industrial polishing cells) presses the disc with the
  commanded F wherever it sits in its stroke, give or take ``flange_stiffness`` N/m around the
  middle: ``head_target`` gives its drive target. Outside process mode the head is a passive
  spring (``robots.HEAD_STIFFNESS``) about its end stop.
* The spindle follows its command with a first-order lag.
* Non-finite entries are replaced by 0 (then clipped); out-of-range entries are clipped to the
  action box. Both are counted per env.
"""

from __future__ import annotations

import math

import torch

from .rotations import axis_angle_to_matrix, matrix_to_axis_angle

ACTION_DIM = 18
SL_P_LEFT, SL_P_RIGHT = slice(0, 3), slice(3, 6)
SL_R_LEFT, SL_R_RIGHT = slice(6, 9), slice(9, 12)
I_OMEGA, I_FEED, I_FORCE = 12, 13, 14
I_SPINDLE, I_GRIP, I_VACUUM = 15, 16, 17
PROCESS_MODE_MIN_FORCE = 0.5  # N


def action_bounds(cfg: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Low/high (18,) of the flat action box from the task file's [action] section."""
    lo = torch.zeros(ACTION_DIM)
    hi = torch.zeros(ACTION_DIM)
    for sl in (SL_P_LEFT, SL_P_RIGHT):
        lo[sl], hi[sl] = torch.tensor(cfg["pos_low"]), torch.tensor(cfg["pos_high"])
    for sl in (SL_R_LEFT, SL_R_RIGHT):
        lo[sl], hi[sl] = -cfg["rotvec_limit"], cfg["rotvec_limit"]
    hi[I_OMEGA], hi[I_FEED], hi[I_FORCE] = cfg["omega_max"], cfg["v_max"], cfg["force_max"]
    lo[I_SPINDLE:], hi[I_SPINDLE:] = -1.0, 1.0
    return lo, hi


def sanitize(action: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Replace non-finite entries by 0 and clip to [lo, hi]. Returns (clean, n_nonfinite (N,), n_clipped (N,))."""
    finite = torch.isfinite(action)
    a = torch.where(finite, action, torch.zeros_like(action))
    clipped = (a < lo) | (a > hi)
    return torch.minimum(torch.maximum(a, lo), hi), (~finite).sum(dim=1), (clipped & finite).sum(dim=1)


def _limit(delta: torch.Tensor, max_norm: torch.Tensor) -> torch.Tensor:
    n = torch.linalg.norm(delta, dim=-1, keepdim=True)
    return delta * torch.clamp(max_norm.unsqueeze(-1) / n.clamp(min=1e-9), max=1.0)


def _rotate_toward(R: torch.Tensor, R_target: torch.Tensor, max_angle: float) -> torch.Tensor:
    rel = matrix_to_axis_angle(R_target @ R.transpose(1, 2))
    step = _limit(rel, torch.full(rel.shape[:1], max_angle, device=rel.device))
    return axis_angle_to_matrix(step) @ R


class ProcessController:
    """Batched controller state: pose references, spindle speed, admittance integral."""

    def __init__(self, tool: dict, num_envs: int, dt: float, device="cpu"):
        self.tool, self.dt = tool, dt
        z = dict(device=device)
        self.ref_pos = torch.zeros(num_envs, 2, 3, **z)      # left, right (world, m)
        self.ref_rot = torch.eye(3, **z).repeat(num_envs, 2, 1, 1)
        self.spindle_rpm = torch.zeros(num_envs, **z)
        self.adm = torch.zeros(num_envs, **z)                # m along the tool axis
        self.process_mode = torch.zeros(num_envs, dtype=torch.bool, **z)
        self.force_cmd = torch.zeros(num_envs, **z)          # N, force the flange holds (0 outside process mode)

    _STATE = ("ref_pos", "ref_rot", "spindle_rpm", "adm", "process_mode", "force_cmd")

    def state_tensors(self):
        return {k: getattr(self, k) for k in self._STATE}

    def load_state_tensors(self, state):
        for k in self._STATE:
            setattr(self, k, state[k].to(getattr(self, k).dtype).clone())

    def reset(self, env_idx) -> None:
        """New episode for ``env_idx``: spindle stopped, no admittance correction, not in process mode."""
        self.spindle_rpm[env_idx] = 0.0
        self.adm[env_idx] = 0.0
        self.process_mode[env_idx] = False
        self.force_cmd[env_idx] = 0.0

    def start_references(self, env_idx, pos: torch.Tensor, rot: torch.Tensor) -> None:
        """Start the pose references at the current TCP poses: pos (n, 2, 3), rot (n, 2, 3, 3)."""
        self.ref_pos[env_idx], self.ref_rot[env_idx] = pos, rot

    def head_target(self) -> torch.Tensor:
        """(N,) drive target (m, head joint position; 0 = extended end stop, negative = pushed in) of
        the contact flange in process mode: at stroke ``flange_mid`` its spring of
        ``flange_stiffness`` N/m presses with exactly the commanded force."""
        return self.force_cmd / self.tool["flange_stiffness"] - self.tool["flange_mid"]

    def step(self, a: torch.Tensor, measured_force: torch.Tensor):
        """One control step. a (N, 18) clean action; measured_force (N,) N.

        Returns targets: positions (N, 2, 3) and rotations (N, 2, 3, 3) in world frame for the IK
        controllers, and the gripper command (N,) in [-1, 1] (-1 closes).
        """
        dt, tool = self.dt, self.tool
        N = a.shape[0]
        spindle_on = a[:, I_SPINDLE] > 0
        cmd_rpm = torch.where(spindle_on, a[:, I_OMEGA], torch.zeros_like(a[:, I_OMEGA]))
        alpha = 1.0 - math.exp(-dt / tool["spindle_time_constant"])
        self.spindle_rpm = self.spindle_rpm + alpha * (cmd_rpm - self.spindle_rpm)

        R_target = axis_angle_to_matrix(torch.stack([a[:, SL_R_LEFT], a[:, SL_R_RIGHT]], dim=1).reshape(-1, 3))
        R_new = _rotate_toward(self.ref_rot.reshape(-1, 3, 3), R_target, tool["rot_speed"] * dt)
        self.ref_rot = R_new.reshape(N, 2, 3, 3)

        fast = torch.full((N,), tool["approach_speed"] * dt, device=a.device)
        left_target = a[:, SL_P_LEFT]
        self.ref_pos[:, 0] = self.ref_pos[:, 0] + _limit(left_target - self.ref_pos[:, 0], fast)

        force_cmd = a[:, I_FORCE]
        self.process_mode = spindle_on & (force_cmd >= PROCESS_MODE_MIN_FORCE)
        self.force_cmd = torch.where(self.process_mode, force_cmd, torch.zeros_like(force_cmd))
        axis = self.ref_rot[:, 1, :, 2]                      # tool z axis (points out of the tool)
        delta = a[:, SL_P_RIGHT] - self.ref_pos[:, 1]
        along = (delta * axis).sum(-1, keepdim=True) * axis
        across = delta - along
        feed = torch.where(self.process_mode, torch.minimum(a[:, I_FEED] * dt, fast), fast)
        self.ref_pos[:, 1] = self.ref_pos[:, 1] + _limit(across, feed) + _limit(along, fast)

        err = torch.where(self.process_mode, force_cmd - measured_force, torch.zeros_like(force_cmd))
        self.adm = torch.where(self.process_mode, self.adm + tool["admittance_gain"] * err * dt, torch.zeros_like(self.adm))
        self.adm = self.adm.clamp(-tool["admittance_limit"], tool["admittance_limit"])
        push = torch.where(self.process_mode, tool["flange_mid"] + self.adm, torch.zeros_like(self.adm))
        pos = self.ref_pos.clone()
        pos[:, 1] = pos[:, 1] + axis * push.unsqueeze(-1)
        grip = torch.where(a[:, I_GRIP] > 0, -torch.ones(N, device=a.device), torch.ones(N, device=a.device))
        return pos, self.ref_rot.clone(), grip
