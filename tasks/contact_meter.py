"""Contact-force measurement for several body pairs at once, averaged over physics substeps.

A task names the pairs it needs (e.g. polishing head vs cabin, each left finger vs cabin) and calls
``accumulate()`` after every physics substep; ``read()`` then gives the mean force of each pair
over the substeps since ``clear()``, in N, world frame, shape (N, 3), acting on the first body.

On the CPU backend one ``px.get_contacts()`` call per substep serves every pair (ManiSkill's
``get_pairwise_contact_forces`` walks the full contact list once per pair). On the GPU backend one
batched impulse query holds all pairs. Averaging over substeps matters: PhysX may report a resting
contact's impulse on alternating substeps only, so a single-substep reading flickers.
"""

from __future__ import annotations

import numpy as np
import torch


class ContactMeter:
    """Mean pairwise contact forces over substeps. ``pairs``: name -> (ManiSkill Actor/Link, Actor/Link)."""

    def __init__(self, scene, pairs: dict[str, tuple], device):
        self.scene, self.names, self.device = scene, list(pairs), device
        self.num_envs = scene.num_envs
        self._sum = torch.zeros(len(self.names), self.num_envs, 3, device=device)
        self._cpu_acc = np.zeros((len(self.names), 3))
        self._count = 0
        if scene.gpu_sim_enabled:
            body_pairs = []
            for a, b in pairs.values():
                body_pairs += list(zip(a._bodies, b._bodies))
            self._query = scene.px.gpu_create_contact_pair_impulse_query(body_pairs)
        else:
            self._index: dict[tuple, tuple[int, float]] = {}
            for k, (a, b) in enumerate(pairs.values()):   # keyed by the physx body components
                ca, cb = a._bodies[0], b._bodies[0]
                self._index[(ca, cb)] = (k, 1.0)
                self._index[(cb, ca)] = (k, -1.0)

    def clear(self) -> None:
        if self.scene.gpu_sim_enabled:
            self._sum.zero_()
        else:
            self._cpu_acc = np.zeros((len(self.names), 3))
        self._count = 0

    def accumulate(self) -> None:
        """Add the current substep's contact impulses (call after each physics step)."""
        if self.scene.gpu_sim_enabled:
            self.scene.px.gpu_query_contact_pair_impulses(self._query)
            imp = self._query.cuda_impulses.torch().reshape(len(self.names), self.num_envs, 3)
            self._sum += imp.to(self.device)
        else:
            acc = self._cpu_acc
            index = self._index
            for contact in self.scene.px.get_contacts():
                hit = index.get(tuple(contact.bodies))
                if hit is not None:
                    k, sign = hit
                    for point in contact.points:
                        acc[k] += sign * point.impulse
        self._count += 1

    def read(self) -> dict[str, torch.Tensor]:
        """Mean force (N, 3) in N per pair since the last ``clear()``; zeros before any substep."""
        timestep = self.scene.px.timestep
        if self.scene.gpu_sim_enabled:
            total = self._sum
        else:
            total = torch.as_tensor(self._cpu_acc, dtype=torch.float32, device=self.device).unsqueeze(1)
        mean = total / (max(self._count, 1) * timestep)
        return {name: mean[k] for k, name in enumerate(self.names)}
