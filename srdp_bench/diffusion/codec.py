"""Action codec: the env's flat action <-> the representation the diffusion model denoises.

Orientation targets in the env's action are axis-angle vectors. Axis-angle is discontinuous at a
rotation angle of pi: the polishing tool points down, about pi from the world frame, and the
scripted expert's right-arm target flips between (+3.1, ., .) and (-3.1, ., .) from one step to
the next for the same physical orientation. Regressing (or denoising) such a target averages the
two branches into a wrong orientation. As Diffusion Policy does for absolute rotations, every
axis-angle triplet is encoded as the continuous 6-D rotation representation (the first two columns
of the rotation matrix; Zhou et al., 2019) and decoded by Gram-Schmidt back to a rotation matrix
and axis-angle. Other dimensions pass through unchanged.

Binary command dimensions (the tool modes ``u``, which the env thresholds at 0) can be declared
with their two demonstrated values ``(off, on)``: they pass through encoding unchanged, and decoding
snaps a sample to ``on`` if it is at least the midpoint of the two, else to ``off``. A diffusion
sample of a two-valued target lands *near* a value, not on it; the scripted expert commands
``off = 0`` for the spindle and the vacuum, exactly at the env's threshold, so an unsnapped sample
a hair above it would switch the tool on. The midpoint is where the demonstrations put the
decision; the result is always one of the two values the expert used.

Position targets can be encoded relative to where the arm is: ``relative`` maps the start of an
xyz triplet of the env action (the left and right TCP targets at 0 and 3) to the index in the flat
state observation where the matching TCP position starts (the task publishes its layout:
``PolishingTaskEnv.state_layout``). Encoding subtracts that position in the *reference
observation* (the last one the chunk is conditioned on), decoding adds it back, so the network
learns "2 mm down from here" instead of a world coordinate that must be reproduced to a
millimetre across a 0.3 m range. The env's action stays absolute; the conversion lives here.

The encoded layout replaces each triplet in place by six numbers, so later indices shift by +3 per
triplet before them: :meth:`ActionCodec.encoded_index` maps an env-action index (e.g. the force
``F`` at 14) to its index in the encoded action (20 with two triplets at 6 and 9). Hooks that work
on sampled actions (guidance, projection) use it.

Position targets can instead be encoded in the *workpiece frame* (``frame``, a
:class:`PlanarFrame`): the horizontal frame of a pose the task publishes in its state (the coating
cabin, the inner section), origin at its x, y, x axis along its yaw, world z kept. The position
triplets in ``framed`` and every rotation triplet are expressed in that frame, so a path the expert
runs on the workpiece is the same numbers in every episode whatever the workpiece's randomised
placement (coating: +-15 mm, +-0.06 rad), and no error integrates from chunk to chunk as it does
with TCP-relative targets. The frame's vertical offset is left out on purpose: the coating cabin
sits on a compliant mount, and a target that followed the mount's deflection would press harder
the more it pressed. The same frame localises the observation (see
:class:`~srdp_bench.diffusion.normalizer.MinMaxNormalizer`'s ``frame``).

A framed triplet's *height* can be made relative to the arm instead (``height_relative``: framed
start -> state index of the TCP position whose z is subtracted): horizontal targets stay in the
workpiece frame, where they do not drift, and the height becomes "this many mm below the tool", the
quantity that sets the contact force through the compliant mount and the arm's stiffness. In the
workpiece frame alone the height is a world z spread over the approach's 0.1 m range.

Arm-relative offsets can be *companded* (``compand``: triplet start -> scale ``s`` in m): each
offset ``d`` of a relative triplet (the height alone of a height-relative one) is encoded as
``s * asinh(d / s)`` and decoded by ``s * sinh(y / s)``, an exact inverse. Near the tool (``|d| << s``)
the code is the offset itself; far away it grows like a logarithm. A linear code spends its
normalised range on the approach moves (a TCP-relative target spans about 0.6 m across a coating
episode), so a millimetre of the polishing path, where the offsets are a few mm, is 0.17% of that
range; with ``s = 5 mm`` the coded range is about 47 mm and the same millimetre about 2% of it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrix (Rodrigues; exact near 0)."""
    theta = torch.linalg.norm(v, dim=-1, keepdim=True)
    small = theta < 1e-8
    axis = v / torch.where(small, torch.ones_like(theta), theta)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    R = eye + s * K + (1 - c) * (K @ K)
    return torch.where(small[..., None], eye + _skew(v), R)


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 3) axis-angle with angle in [0, pi], stable near 0 and pi
    (through a unit quaternion chosen by Shepperd's method, w >= 0)."""
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], dim=-2)  # (..., 4, 4): each row is 4|q|*q_pivot * q for one pivot
    diag = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / torch.linalg.norm(q, dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, xyz = q[..., 0], q[..., 1:]
    s = torch.linalg.norm(xyz, dim=-1)
    angle = 2 * torch.atan2(s, w)
    scale = torch.where(s > 1e-8, angle / s.clamp(min=1e-12), 2.0 / w.clamp(min=1e-12))
    return xyz * scale[..., None]


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): first column, then second column."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (any non-degenerate input gives a rotation)."""
    a, b = d6[..., :3], d6[..., 3:]
    x = a / torch.linalg.norm(a, dim=-1, keepdim=True).clamp(min=1e-8)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / torch.linalg.norm(b, dim=-1, keepdim=True).clamp(min=1e-8)
    z = torch.linalg.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


VERSION = 2   # 1: absolute world-frame position targets (before ``relative``); refused on load


def _rot_z(yaw: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations about world z by ``yaw`` (...) rad."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*yaw.shape, 3, 3)


class PlanarFrame:
    """The horizontal frame of the pose at ``pose_index`` of a flat state (p xyz m, q wxyz): origin at
    its (x, y), x axis along its yaw about world z, z the world's. ``obs_points``: state indices where
    position triplets start that :meth:`localize_obs` expresses in this frame."""

    def __init__(self, pose_index: int, obs_points: Sequence[int] = ()):
        self.pose_index = int(pose_index)
        self.obs_points = tuple(int(i) for i in obs_points)
        if self.pose_index < 0 or any(i < 0 or self.pose_index - 3 < i < self.pose_index + 7 for i in self.obs_points):
            raise ValueError(f"frame pose at {self.pose_index} overlaps a localised point in {self.obs_points}")

    def origin_yaw(self, ref_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 2) origin m and (...) yaw rad of the reference pose in states ``ref_obs`` (..., D)."""
        i = self.pose_index
        w, x, y, z = (ref_obs[..., i + 3 + k] for k in range(4))
        return ref_obs[..., i:i + 2], torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    def rotation(self, ref_obs: torch.Tensor) -> torch.Tensor:
        """(..., 3, 3) the frame's rotation in the world."""
        return _rot_z(self.origin_yaw(ref_obs)[1])

    def to_local(self, p: torch.Tensor, ref_obs: torch.Tensor) -> torch.Tensor:
        """World points ``p`` (..., 3) -> frame coordinates; ``ref_obs`` broadcasts against ``p[..., 0]``."""
        o, c, s = self._origin_cos_sin(ref_obs)
        dx, dy = p[..., 0] - o[..., 0], p[..., 1] - o[..., 1]
        return torch.stack([c * dx + s * dy, -s * dx + c * dy, p[..., 2]], dim=-1)

    def _origin_cos_sin(self, ref_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        o, yaw = self.origin_yaw(ref_obs)
        return o, torch.cos(yaw), torch.sin(yaw)

    def to_world(self, q: torch.Tensor, ref_obs: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_local`."""
        o, yaw = self.origin_yaw(ref_obs)
        c, s = torch.cos(yaw), torch.sin(yaw)
        return torch.stack([o[..., 0] + c * q[..., 0] - s * q[..., 1], o[..., 1] + s * q[..., 0] + c * q[..., 1],
                            q[..., 2]], dim=-1)

    def localize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """States (..., D) with each ``obs_points`` triplet in this frame (each state its own frame)."""
        if not self.obs_points:
            return obs
        # every triplet at once, with the frame read once: the same elementwise arithmetic as
        # to_local's per triplet (so the same bits), in a few calls instead of a dozen per triplet
        o, c, s = self._origin_cos_sin(obs)
        xi, yi = self._xy_index(obs.device)
        dx, dy = obs[..., xi] - o[..., :1], obs[..., yi] - o[..., 1:]
        c, s = c.unsqueeze(-1), s.unsqueeze(-1)
        out = obs.clone()
        out[..., xi] = c * dx + s * dy
        out[..., yi] = -s * dx + c * dy
        return out

    def _xy_index(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The localised triplets' x and y indices, (P,) long each on ``device`` (cached)."""
        cached = getattr(self, "_xy", None)
        if cached is None or cached[0].device != torch.device(device):
            xi = torch.tensor(self.obs_points, dtype=torch.long, device=device)
            cached = self._xy = (xi, xi + 1)
        return cached

    def state_dict(self) -> dict:
        return {"pose_index": self.pose_index, "obs_points": list(self.obs_points)}

    @classmethod
    def from_state_dict(cls, d: dict | None) -> "PlanarFrame | None":
        return None if d is None else cls(int(d["pose_index"]), d.get("obs_points", ()))


class ActionCodec:
    """Encodes the axis-angle triplets starting at ``rotvec_starts`` as 6-D rotations and the position
    triplets in ``relative`` (action start -> observation index of the reference position) relative
    to the reference observation, or the triplets in ``framed`` and every rotation in the workpiece
    ``frame`` (see module doc)."""

    def __init__(self, raw_dim: int, rotvec_starts: Sequence[int] = (),
                 binary: dict[int, tuple[float, float]] | None = None, relative: dict[int, int] | None = None,
                 frame: PlanarFrame | None = None, framed: Sequence[int] = (),
                 height_relative: dict[int, int] | None = None, compand: dict[int, float] | None = None):
        starts = sorted(int(s) for s in rotvec_starts)
        if any(s < 0 or s + 3 > raw_dim for s in starts) or any(b - a < 3 for a, b in zip(starts, starts[1:])):
            raise ValueError(f"rotvec triplets at {starts} do not fit a {raw_dim}-d action without overlap")
        self.relative = {int(a): int(o) for a, o in (relative or {}).items()}
        for a, o in self.relative.items():
            if a < 0 or a + 3 > raw_dim or o < 0 or any(s < a + 3 and a < s + 3 for s in starts):
                raise ValueError(f"relative position triplet at {a} (observation index {o}) is outside the "
                                 f"action or overlaps a rotation triplet")
        self.frame, self.framed = frame, tuple(sorted(int(a) for a in framed))
        if self.framed and frame is None:
            raise ValueError("framed position triplets need a frame")
        for a in self.framed:
            if a < 0 or a + 3 > raw_dim or a in self.relative or any(s < a + 3 and a < s + 3 for s in starts):
                raise ValueError(f"framed position triplet at {a} is outside the action, relative, or overlaps "
                                 f"a rotation triplet")
        self.height_relative = {int(a): int(o) for a, o in (height_relative or {}).items()}
        for a, o in self.height_relative.items():
            if a not in self.framed or o < 0:
                raise ValueError(f"height-relative triplet at {a} (observation index {o}) is not a framed triplet")
        self.compand = {int(a): float(sc) for a, sc in (compand or {}).items()}
        for a, sc in self.compand.items():
            if a not in self.relative and a not in self.height_relative:
                raise ValueError(f"companded triplet at {a} is neither relative nor height-relative")
            if not (sc > 0 and math.isfinite(sc)):
                raise ValueError(f"compand scale of triplet {a} must be a positive length in m, got {sc}")
        self.raw_dim, self.rotvec_starts = int(raw_dim), tuple(starts)
        self.encoded_dim = self.raw_dim + 3 * len(starts)
        self.binary: dict[int, tuple[float, float]] = {}
        for i, (off, on) in (binary or {}).items():
            i = int(i)
            if not 0 <= i < raw_dim or any(s <= i < s + 3 for s in starts):
                raise ValueError(f"binary dimension {i} is outside the action or inside a rotation triplet")
            if not float(off) < float(on):
                raise ValueError(f"binary dimension {i}: need off < on, got ({off}, {on})")
            self.binary[i] = (float(off), float(on))

    @classmethod
    def fit(cls, actions: torch.Tensor, rotvec_starts: Sequence[int] = (), binary_dims: Sequence[int] = (),
            relative: dict[int, int] | None = None, frame: PlanarFrame | None = None,
            framed: Sequence[int] = (), height_relative: dict[int, int] | None = None,
            compand: dict[int, float] | None = None) -> "ActionCodec":
        """Codec for demo ``actions`` (N, A): each binary dimension's ``(off, on)`` is its (min, max) there.

        A binary dimension must take at least two values; values between them (the expert's gripper
        uses -1 and 0 for open, 1 for closed) decode to whichever end their side of the midpoint is.
        """
        binary = {}
        for i in binary_dims:
            vals = torch.unique(actions[:, int(i)])
            if vals.numel() < 2:
                raise ValueError(f"action dimension {i} is constant in the demos ({vals.tolist()}); "
                                 f"it cannot be a binary dimension")
            binary[int(i)] = (float(vals[0]), float(vals[-1]))
        return cls(actions.shape[-1], rotvec_starts, binary, relative, frame, framed, height_relative, compand)

    def encoded_index(self, i: int) -> int:
        """Index in the encoded action of env-action dimension ``i`` (not inside a rotation triplet)."""
        if any(s <= i < s + 3 for s in self.rotvec_starts):
            raise ValueError(f"action dimension {i} is part of a rotation triplet")
        return i + 3 * sum(1 for s in self.rotvec_starts if s < i)

    def _shift(self, a: torch.Tensor, ref_obs: torch.Tensor | None, sign: float) -> torch.Tensor:
        """``a`` with each relative triplet moved by ``sign`` times its reference position and each
        framed triplet taken into (sign -1) or out of (+1) the frame, its height relative to its
        reference TCP's where ``height_relative`` says so; ``ref_obs`` is (..., D) for
        actions (..., A) or (..., T, A) (one reference for the whole chunk)."""
        if not self.relative and self.frame is None:
            return a
        ref = self._reference(ref_obs, a)
        out = a.clone()
        for start, o in self.relative.items():
            out[..., start:start + 3] = a[..., start:start + 3] + sign * ref[..., o:o + 3]
        if self.framed:
            for start in self.framed:
                p = a[..., start:start + 3]
                o = self.height_relative.get(start)
                if sign < 0:
                    p = self.frame.to_local(p, ref)
                    if o is not None:
                        p = torch.cat([p[..., :2], p[..., 2:] - ref[..., o + 2:o + 3]], dim=-1)
                else:
                    if o is not None:
                        p = torch.cat([p[..., :2], p[..., 2:] + ref[..., o + 2:o + 3]], dim=-1)
                    p = self.frame.to_world(p, ref)
                out[..., start:start + 3] = p
        return out

    def _compand(self, a: torch.Tensor, inverse: bool) -> torch.Tensor:
        """``a`` (..., A) (arm-relative offsets) with each companded offset taken to ``s asinh(d / s)``
        (``inverse``: back by ``s sinh(y / s)``); the rest unchanged."""
        if not self.compand:
            return a
        out = a.clone()
        for start, sc in self.compand.items():
            sl = slice(start + 2, start + 3) if start in self.height_relative else slice(start, start + 3)
            x = a[..., sl].double() / sc       # float64: exact to float32 rounding far from the tool
            out[..., sl] = (sc * (torch.sinh(x) if inverse else torch.asinh(x))).to(a.dtype)
        return out

    def _frame_rotation(self, ref_obs: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
        """(..., 1 or T, 3, 3) the frame's rotation broadcastable against ``like`` (..., T, A), or None."""
        if self.frame is None:
            return None
        return self.frame.rotation(self._reference(ref_obs, like))

    @staticmethod
    def _reference(ref_obs: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        """``ref_obs`` (..., D) in ``like``'s dtype, with a time axis added when ``like`` is a chunk."""
        if ref_obs is None:
            raise ValueError("this codec encodes positions relative to the observation: pass ref_obs")
        ref = ref_obs.to(like.dtype)
        return ref.unsqueeze(-2) if ref.dim() == like.dim() - 1 else ref

    def encode(self, a: torch.Tensor, ref_obs: torch.Tensor | None = None) -> torch.Tensor:
        """Env actions (..., A) -> encoded (..., encoded_dim); ``ref_obs`` (..., D): the raw reference
        observation, needed when positions are relative."""
        if a.shape[-1] != self.raw_dim:
            raise ValueError(f"expected {self.raw_dim}-d actions, got {a.shape[-1]}")
        a = self._compand(self._shift(a, ref_obs, -1.0), inverse=False)
        if not self.rotvec_starts:
            return a
        Rf = self._frame_rotation(ref_obs, a)
        parts, prev = [], 0
        for s in self.rotvec_starts:
            R = axis_angle_to_matrix(a[..., s:s + 3])
            if Rf is not None:
                R = Rf.transpose(-1, -2) @ R
            parts += [a[..., prev:s], matrix_to_rot6d(R)]
            prev = s + 3
        parts.append(a[..., prev:])
        return torch.cat(parts, dim=-1)

    def decode(self, e: torch.Tensor, ref_obs: torch.Tensor | None = None) -> torch.Tensor:
        """Encoded (..., encoded_dim) -> env actions (..., A); ``ref_obs`` as for :meth:`encode`."""
        a = self._compand(self._decode(e, self._frame_rotation(ref_obs, e)), inverse=True)
        return self._shift(a, ref_obs, +1.0)

    def _decode(self, e: torch.Tensor, Rf: torch.Tensor | None = None) -> torch.Tensor:
        if e.shape[-1] != self.encoded_dim:
            raise ValueError(f"expected {self.encoded_dim}-d encoded actions, got {e.shape[-1]}")
        if self.binary:
            e = e.clone()
            for i, (off, on) in self.binary.items():
                j = self.encoded_index(i)
                e[..., j] = torch.where(e[..., j] >= 0.5 * (off + on), torch.full_like(e[..., j], on),
                                        torch.full_like(e[..., j], off))
        if not self.rotvec_starts:
            return e
        parts, j, prev = [], 0, 0
        for s in self.rotvec_starts:
            n = s - prev
            parts.append(e[..., j:j + n])
            j += n
            R = rot6d_to_matrix(e[..., j:j + 6])
            parts.append(matrix_to_axis_angle(R if Rf is None else Rf @ R))
            j += 6
            prev = s + 3
        parts.append(e[..., j:])
        return torch.cat(parts, dim=-1)

    def state_dict(self) -> dict:
        return {"version": VERSION, "raw_dim": self.raw_dim, "rotvec_starts": list(self.rotvec_starts),
                "binary": {str(i): [off, on] for i, (off, on) in sorted(self.binary.items())},
                "relative": {str(a): o for a, o in sorted(self.relative.items())},
                "frame": None if self.frame is None else self.frame.state_dict(), "framed": list(self.framed),
                "height_relative": {str(a): o for a, o in sorted(self.height_relative.items())},
                "compand": {str(a): sc for a, sc in sorted(self.compand.items())}}

    @classmethod
    def from_state_dict(cls, d: dict) -> "ActionCodec":
        """Codec saved by :meth:`state_dict`; a version-1 codec (absolute world-frame targets, before
        the relative codec) raises ValueError saying so."""
        if int(d.get("version", 1)) != VERSION:
            raise ValueError(f"action codec version {d.get('version', 1)} (absolute world-frame position targets); "
                             f"this srdp-bench uses version {VERSION} (targets relative to the TCP): retrain")
        binary = {int(i): (float(v[0]), float(v[1])) for i, v in (d.get("binary") or {}).items()}
        relative = {int(a): int(o) for a, o in (d.get("relative") or {}).items()}
        return cls(int(d["raw_dim"]), d.get("rotvec_starts", ()), binary, relative,
                   PlanarFrame.from_state_dict(d.get("frame")), d.get("framed", ()),
                   {int(a): int(o) for a, o in (d.get("height_relative") or {}).items()},
                   {int(a): float(sc) for a, sc in (d.get("compand") or {}).items()})
