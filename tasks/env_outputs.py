"""What a polishing env gives out (mixed into ``PolishingTaskEnv``): the task part of the
observation, the flat state's layout, ``info`` (``evaluate``), and the task state saved with
``get_state_dict`` so that a recorded episode replays exactly.
"""

from __future__ import annotations

import numpy as np
import torch

from .process_controller import I_VACUUM


class EnvOutputs:
    """Observation, info and replay state (uses the env's attributes)."""

    def _get_obs_extra(self, info: dict):
        """Task part of the observation (every mode; object poses in state modes only):

        * ``left_tcp_pose``, ``right_tcp_pose`` (N, 7): TCP poses, world [p m, q wxyz];
        * ``force`` (N, 1) N: normal polishing force of the spindle head, with sensor noise (the
          head's force sensor);
        * ``tool_mode`` (N, 3): spindle rpm / 1000 (tachometer), gripper opening m (finger
          encoders), vacuum on;
        * ``support_force`` (N, 1) N: magnitude of the contact force between the gripper arm and
          the workpiece (the pad press while stabilising), substep-averaged: what the arm's joint
          torque sensing gives;
        * ``surface_finish``: per worked region, (N, ``observation.finish_bins``) processed
          fraction of the region's cells per angular sector about its centre (cells with at least
          the stage's ``min_dwell`` s of disc contact): what a camera sees as the polished area.
          It says where the disc has worked, not how rough the surface is.
        """
        obs = dict(
            left_tcp_pose=self.pose_of(self.left.tcp).raw_pose,
            right_tcp_pose=self.pose_of(self.right.tcp).raw_pose,
            force=self.force_meas.unsqueeze(1),
            tool_mode=torch.stack([self.controller.spindle_rpm / 1000.0,
                                   self.left.robot.get_qpos()[:, -2:].sum(1),
                                   (self.last_action[:, I_VACUUM] > 0).float()], dim=1),
        )
        obs["support_force"] = self.support_force.unsqueeze(1)
        bins = self.cfg["observation"]["finish_bins"]
        obs["surface_finish"] = {name: region.finish_map(self.cfg.stages[self.region_stage[name]]["min_dwell"], bins)
                                 for name, region in self.regions.items()}
        if self._obs_mode in ("state", "state_dict"):
            obs.update(self._object_poses())
        return obs

    def state_layout(self) -> dict[str, tuple[int, int]]:
        """Where each key of the observation lies in the flat ``state`` vector, as ``{"agent/<uid>/qpos":
        (start, stop), ..., "extra/left_tcp_pose": (start, stop), "extra/surface_finish/square": ...}``
        (ManiSkill flattens the state dict in insertion order). What policies may use to find, e.g.,
        the TCP positions in a flat observation; checked against the flat size."""
        obs = self._get_obs_state_dict(self.get_info())
        layout: dict[str, tuple[int, int]] = {}
        pos = 0

        def walk(d: dict, prefix: str) -> None:
            nonlocal pos
            for k, v in d.items():
                if isinstance(v, dict):
                    walk(v, f"{prefix}{k}/")
                    continue
                width = 1 if v.dim() == 1 else int(v.shape[-1])
                layout[prefix + k] = (pos, pos + width)
                pos += width

        walk(obs, "")
        total = int(self.single_observation_space.shape[-1]) if self._obs_mode == "state" else pos
        if pos != total:
            raise RuntimeError(f"state layout covers {pos} values, the flat state has {total}")
        return layout

    def workpiece_pose_key(self) -> str:
        """``state_layout`` key of the pose (p, q wxyz) of the part the process stages work on, published
        so that a policy can express targets and observations in the workpiece's frame."""
        return f"extra/{self.WORKPIECE_POSE}"

    def evaluate(self) -> dict:
        tr = self.tracker
        done = tr.workflow_done
        all_ok = tr.success.all(dim=1)
        info = dict(
            success=done & all_ok, fail=done & ~all_ok, workflow_done=done,
            stage=tr.stage.clone(), stage_done=tr.done.clone(), stage_success=tr.success.clone(),
            stage_category=tr.category.clone(), stage_flags=tr.flags.clone(), stage_signals=tr.raw.clone(),
            transition_done=tr.trans_done.clone(), transition_success=tr.trans_success.clone(),
            transition_reason=tr.trans_reason.clone(), prompted=tr.prompted.clone(), skipped=tr.skipped.clone(),
            activity=self.activity.clone(), force=self.force_meas.clone(), feed=self.feed_meas.clone(),
            spindle_rpm=self.controller.spindle_rpm.clone(), support_force=self.support_force.clone(),
            vibration=self.vibration.clone(),
            action_nonfinite=self.counters[:, 0].clone(), action_clipped=self.counters[:, 1].clone(),
        )
        self._task_info(info)
        for name, region in self.regions.items():
            st = self.cfg.stages[self.region_stage[name]]
            info[f"ra_points_{name}"] = region.ra_points().clone()
            info[f"coverage_{name}"] = region.coverage(st["min_dwell"])
        return info

    _BUFFERS = ("law_params", "force_meas", "feed_meas", "support_force", "press_mode", "vib_hist", "vibration",
                "excite_amp", "sim_time", "counters", "acc", "timers", "ref_ready", "face_prev", "activity", "last_action")

    def _task_state(self) -> dict[str, torch.Tensor]:
        parts = {}
        for prefix, obj in (("tracker", self.tracker), ("ctrl", self.controller)):
            for k, v in obj.state_tensors().items():
                parts[f"{prefix}.{k}"] = v
        for name, region in self.regions.items():
            for k, v in region.state_tensors().items():
                parts[f"{name}.{k}"] = v
        for k in self._BUFFERS + self.TASK_STATE:
            parts[k] = getattr(self, k)
        return {k: v.reshape(self.num_envs, -1).float() for k, v in parts.items()}

    def get_state_dict(self):
        state = super().get_state_dict()
        state["task"] = {k: v.clone() for k, v in self._task_state().items()}
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)
        self._sim_version += 1
        self._mount_at_rest = False
        if task is None:
            return
        task = {k: torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v, device=self.device)
                for k, v in task.items()}
        if env_idx is not None:
            raise NotImplementedError("partial task-state restore is not supported; restore all envs")
        restored: dict[str, dict[str, torch.Tensor]] = {}
        for k, v in task.items():
            ref_full = self._lookup(k)
            v = v.reshape(ref_full.shape).to(ref_full.dtype)
            owner, _, attr = k.partition(".")
            if attr:
                restored.setdefault(owner, {})[attr] = v
            else:
                setattr(self, k, v.clone())
        for owner, tensors in restored.items():
            self._state_owner(owner).load_state_tensors(tensors)
        self._set_press_mode(self.press_mode.clone(), force=True)   # drive gains follow the restored modes
        self._apply_flange(force=True)

    def _lookup(self, key: str) -> torch.Tensor:
        owner, _, attr = key.partition(".")
        return getattr(self._state_owner(owner), attr) if attr else getattr(self, key)

    def _state_owner(self, owner: str):
        """The object whose tensors are stored under ``owner.*`` in the task state."""
        return {"tracker": self.tracker, "ctrl": self.controller}.get(owner) or self.regions[owner]
