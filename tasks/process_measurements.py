"""What a polishing env measures every control step (mixed into ``PolishingTaskEnv``).

After the physics of a control step (``_after_control``): the disc face's position in the
workpiece frame, the substep-averaged SAPIEN contact forces (``ContactMeter``) giving the normal
polishing force with sensor noise and the left arm's support force, the feed from the disc face's
displacement, the workpiece vibration at the mount's excitation frequency (a lock-in fit over a
window of mount displacement), the process on every region (each process stage's ``work``), the
task's own measurements (``_task_update``) and the current stage's completion (each stage object's
``completion``, :mod:`.stage_kinds`), handed to the stage tracker. Around each physics substep:
the mount's base excitation from the polishing load (``_before_simulation_step``) and the contact
accumulation (``_after_simulation_step``).
"""

from __future__ import annotations

import math

import torch

from .contact_meter import ContactMeter
from .rotations import quat_to_matrix

SPINDLE_ON_RPM = 500.0     # rpm above which the spindle counts as running
TOUCH_FORCE = 0.5          # N: measured force that counts as contact
SUPPORT_NEAR_PAD = 0.05    # m: left TCP this close to the pad top counts as supporting


class ProcessMeasurements:
    """The measuring half of ``PolishingTaskEnv``'s control step (uses the env's attributes)."""

    def _support_vector(self, forces: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N, 3) N: the contact force on the gripper arm from the workpiece (the ``support_*`` pairs)."""
        return sum(f for k, f in forces.items() if k.startswith("support_"))

    def disc_face(self) -> torch.Tensor:
        """World position (N, 3) of the (compressed) disc face centre."""
        tcp = self.pose_of(self.right.tcp)
        axis = quat_to_matrix(tcp.q)[:, :, 2]
        return tcp.p - axis * self.right.head_compression.unsqueeze(-1)

    def _before_simulation_step(self):
        m = self.cfg["mount"]
        self.sim_time += 1.0 / self.cfg.sim_freq
        excited = bool((self.excite_amp != 0).any())
        if not excited and self._mount_at_rest:
            return
        phase = 2 * math.pi * m["excite_freq"] * (self.sim_time - 1.0 / self.cfg.sim_freq)
        target = self.excite_amp * torch.sin(phase) + self._mount_bias()
        if self.gpu_sim_enabled:
            self.mount_joint.set_drive_target(target)
        else:   # the physx joint directly: the batched wrapper costs ~50 us per call on one env
            self.mount_joint._objs[0].set_drive_target(float(target[0]))
        self._mount_at_rest = not excited

    def _after_simulation_step(self):
        self._sim_version += 1
        self.contacts.accumulate()

    @property
    def contacts(self) -> ContactMeter:
        """Substep-averaged contact forces of the pairs the task measures (built on first use)."""
        if self._contacts is None:
            self._contacts = ContactMeter(self.scene, self._contact_pairs(), self.device)
        return self._contacts

    @staticmethod
    def _lockin_rows(window: int, freq_hz: float, dt: float) -> torch.Tensor:
        """(window, 2) matrix taking a window of mount displacement samples (m, oldest first, one per
        control step ``dt`` s) to the least-squares sine and cosine amplitudes at ``freq_hz`` of the
        fit ``z = a + b k + c sin(w k dt) + d cos(w k dt)``; the vibration amplitude is ``|(c, d)|``.

        This is what a vibration monitor tuned to the excitation does (a band-pass or tracking filter
        on an accelerometer at the mount): a steady sinusoid of amplitude A reads A exactly, and the
        offset and drift terms absorb the slow sag and most of a one-step shift of it (a 1 mm step
        inside the 20-step window reads 0.04-0.12 mm depending on where it falls; the
        step-difference RMS this replaces read 0.21 mm wherever it fell).
        """
        k = torch.arange(window, dtype=torch.float64)
        ph = 2 * math.pi * freq_hz * dt * k
        X = torch.stack([torch.ones_like(k), k / window, torch.sin(ph), torch.cos(ph)], dim=1)
        return torch.linalg.pinv(X)[2:4].T.to(torch.float32)

    def _after_control(self, a: torch.Tensor):
        cfg, dt = self.cfg, self.cfg.dt
        tool = cfg["tool"]
        N, d = self.num_envs, self.device
        # --- measurements
        face_l = self.to_local(self.disc_face())
        height, n_l, coords = self._locate(face_l)
        n_w = self.to_world(n_l, vec=True)
        forces = self.contacts.read()
        f_vec = sum(f for k, f in forces.items() if k.startswith("head"))
        g = torch.Generator(device="cpu").manual_seed(int(self._episode_seed[0]) * 100003 + int(self.elapsed_steps[0]))
        noise = torch.randn(N, generator=g).to(d) * tool["force_noise"]
        f_true = (f_vec * n_w).sum(-1).abs()
        self.force_meas = torch.where(f_true > 1e-3, (f_true + noise).clamp(min=0.0), torch.zeros_like(f_true))
        # feed = tangential displacement of the disc face over the step, in the local frame (the
        # instantaneous link velocity at the step's end under-reads the PD arm's stop-and-go motion)
        disp = face_l - self.face_prev
        tang = disp - (disp * n_l).sum(-1, keepdim=True) * n_l
        self.feed_meas = torch.linalg.norm(tang, dim=-1) / dt
        self.face_prev = face_l
        rpm = self.controller.spindle_rpm
        touching = (height < tool["contact_gap"]) & (self.force_meas > TOUCH_FORCE)
        spinning = rpm > SPINDLE_ON_RPM
        # left support on the pad
        self.support_force = torch.linalg.norm(self._support_vector(forces), dim=-1)
        near_pad = torch.linalg.norm(self.to_local(self.pose_of(self.left.tcp).p) - self._pad_top, dim=-1) < SUPPORT_NEAR_PAD
        self.holding = near_pad & (self.support_force > 1.0)
        self._set_press_mode(near_pad)
        # workpiece vibration amplitude (m) at the excitation frequency over the last window of mount
        # displacement (see _lockin_rows): the mount's sag stepping when the disc touches down or the
        # press force changes is a shift of its rest point, not vibration, and stays out of it
        z = self.mount.get_qpos()[:, 0]
        self.vib_hist = torch.cat([self.vib_hist[:, 1:], z.unsqueeze(1)], dim=1)
        self.vibration = torch.linalg.norm(self.vib_hist @ self._vib_lockin, dim=-1)
        # --- process on each region
        activity = torch.zeros(N, len(self.cfg.stages), dtype=torch.bool, device=d)
        activity[:, self._stab_idx] = self.holding
        law = self.law_params.unbind(1)
        polishing_any = torch.zeros(N, dtype=torch.bool, device=d)
        cur = self.tracker.stage
        for h in self._process_handlers:
            polishing = h.work(touching, spinning, coords[h.st["region"]], height, law, a)
            polishing_any |= polishing
            activity[:, h.index] = polishing
        self._task_update(a, forces, activity)
        self.activity = activity
        # --- completion of the current stage
        complete = self._completion(cur, dt)
        self.tracker.step(activity, complete, self._evaluate_stage)
        ended_now = self.tracker.stage != cur
        if ended_now.any():
            self.acc[ended_now] = 0
            self.timers[ended_now] = 0
        polish_load = torch.where(polishing_any, self.force_meas * (rpm / self.law.omega_ref), torch.zeros_like(rpm))
        self.excite_amp = cfg["mount"]["excite_gain"] * polish_load

    def _completion(self, cur: torch.Tensor, dt: float) -> torch.Tensor:
        """(N,) the current stage ``cur`` (N,) of each env is complete (its stage object's rule)."""
        complete = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        for h in self.stage_handlers:
            mine = cur == h.index
            if mine.any():
                complete |= mine & h.completion(mine, dt)
        return complete

    def _evaluate_stage(self, s: int, mask: torch.Tensor):
        """The tracker's evaluator: stage ``s``'s (success, flags, raw) from its stage object."""
        return self.stage_handlers[s].evaluate()
