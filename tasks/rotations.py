"""Batched rotation conversions with few tensor ops (the per-step hot path of the tasks).

Same conventions as ``mani_skill.utils.geometry.rotation_conversions``: quaternions are (..., 4)
``wxyz``, matrices (..., 3, 3) act on column vectors, axis-angle vectors (..., 3) in rad. The
ManiSkill versions are general but issue dozens of tiny tensor ops per call, which dominates a
CPU control step with one env; these use a handful of vectorised ops and work on any device.
"""

from __future__ import annotations

import torch

# R_ij = sum_ab q_a q_b B[a, b, i, j] for a unit quaternion q = (w, x, y, z).
_B = torch.zeros(4, 4, 3, 3)
for (a, b, i, j, v) in [
    (0, 0, 0, 0, 1), (1, 1, 0, 0, 1), (2, 2, 0, 0, -1), (3, 3, 0, 0, -1),
    (0, 0, 1, 1, 1), (1, 1, 1, 1, -1), (2, 2, 1, 1, 1), (3, 3, 1, 1, -1),
    (0, 0, 2, 2, 1), (1, 1, 2, 2, -1), (2, 2, 2, 2, -1), (3, 3, 2, 2, 1),
    (1, 2, 0, 1, 2), (0, 3, 0, 1, -2), (1, 3, 0, 2, 2), (0, 2, 0, 2, 2),
    (1, 2, 1, 0, 2), (0, 3, 1, 0, 2), (2, 3, 1, 2, 2), (0, 1, 1, 2, -2),
    (1, 3, 2, 0, 2), (0, 2, 2, 0, -2), (2, 3, 2, 1, 2), (0, 1, 2, 1, 2),
]:
    _B[a, b, i, j] = v

# Shepperd's method: four candidate (unnormalised) quaternions, each linear in (1, vec(R)).
# Row k of candidate c: coefficient of [1, m00, m01, m02, m10, m11, m12, m20, m21, m22].
_CAND = torch.tensor([
    [[1, 1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, -1, 0, 1, 0],
     [0, 0, 0, 1, 0, 0, 0, -1, 0, 0], [0, 0, -1, 0, 1, 0, 0, 0, 0, 0]],
    [[0, 0, 0, 0, 0, 0, -1, 0, 1, 0], [1, 1, 0, 0, 0, -1, 0, 0, 0, -1],
     [0, 0, 1, 0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0, 1, 0, 0]],
    [[0, 0, 0, 1, 0, 0, 0, -1, 0, 0], [0, 0, 1, 0, 1, 0, 0, 0, 0, 0],
     [1, -1, 0, 0, 0, 1, 0, 0, 0, -1], [0, 0, 0, 0, 0, 0, 1, 0, 1, 0]],
    [[0, 0, -1, 0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0, 1, 0, 0],
     [0, 0, 0, 0, 0, 0, 1, 0, 1, 0], [1, -1, 0, 0, 0, -1, 0, 0, 0, 1]],
], dtype=torch.float32)


_B_FLAT = _B.reshape(16, 9)
_CAND_FLAT = _CAND.reshape(16, 10).T.contiguous()   # (10, 16): feats @ -> candidates, row-major (c, k)


def _const(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t if (t.device == like.device and t.dtype == like.dtype) else t.to(like)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz quaternions (normalised here) -> (..., 3, 3) rotation matrices."""
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    outer = (q.unsqueeze(-1) * q.unsqueeze(-2)).reshape(*q.shape[:-1], 16)
    return (outer @ _const(_B_FLAT, q)).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit wxyz quaternions with w >= 0."""
    feats = torch.cat([torch.ones_like(R[..., :1, 0]), R.reshape(*R.shape[:-2], 9)], dim=-1)  # (..., 10)
    cands = (feats @ _const(_CAND_FLAT, R)).reshape(*feats.shape[:-1], 4, 4)                   # (..., 4, 4)
    best = torch.diagonal(cands, dim1=-2, dim2=-1).argmax(dim=-1, keepdim=True)              # (..., 1)
    q = torch.gather(cands, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle vectors, angle in [0, pi]."""
    q = matrix_to_quat(R)
    v = q[..., 1:]
    s = torch.linalg.norm(v, dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    scale = torch.where(s > 1e-7, angle / s.clamp(min=1e-12), torch.full_like(s, 2.0))
    return v * scale


def axis_angle_to_matrix(r: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle vectors -> (..., 3, 3) rotation matrices."""
    angle = torch.linalg.norm(r, dim=-1, keepdim=True)
    half = 0.5 * angle
    scale = torch.where(angle > 1e-7, torch.sin(half) / angle.clamp(min=1e-12), 0.5 - angle**2 / 48)
    return quat_to_matrix(torch.cat([torch.cos(half), r * scale], dim=-1))
