"""True polishing-process simulation: surface cells with roughness, removed depth and dust.

This is the simulator's ground truth. Policies never see it; they may only use the calibrated
model in ``srdp_bench`` that is fitted from calibration runs.

Model (per cell, per control step of length dt, for the cells under the disc):
    Ra_eq   = ra_unit * C_s * (F/F_ref)^alpha * (omega/omega_ref)^beta * (v/v_ref)^gamma * noise_cell
    dh      = preston * F * omega * dt                       removed depth, um (Preston-like)
    Ra     <- Ra_eq + (Ra - Ra_eq) * exp(-dh / relax_depth)  roughness relaxes with removal
    depth  += dh;  dust += dust_per_um * dh;  dwell += dt
F, omega and v are the *achieved* normal force (N), spindle speed (rpm) and feed (m/s).
Dust under the vacuum nozzle decays as dust <- dust * exp(-pickup_rate * dt).
All state is batched: tensors of shape (N, M) for N envs and M cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class RoughnessLaw:
    """Nominal normalised power law Ra_eq = C (F/F_ref)^a (w/w_ref)^b (v/v_ref)^g (units ra_unit)."""

    C: float
    alpha: float
    beta: float
    gamma: float
    F_ref: float
    omega_ref: float
    v_ref: float
    ra_unit: float = 1.0

    def ra_eq(self, F, omega, v, C=None, alpha=None, beta=None, gamma=None):
        """Equilibrium roughness (um) for force F (N), speed omega (rpm), feed v (m/s); broadcasts."""
        C = self.C if C is None else C
        alpha = self.alpha if alpha is None else alpha
        beta = self.beta if beta is None else beta
        gamma = self.gamma if gamma is None else gamma
        eps = 1e-6
        Fn = torch.clamp(torch.as_tensor(F) / self.F_ref, min=eps)
        wn = torch.clamp(torch.as_tensor(omega) / self.omega_ref, min=eps)
        vn = torch.clamp(torch.as_tensor(v) / self.v_ref, min=eps)
        return self.ra_unit * C * Fn**alpha * wn**beta * vn**gamma

    def feed_for(self, target_ra: float, F: float, omega: float, stage_factor: float = 1.0) -> float:
        """Feed (m/s) on the nominal iso-roughness curve for target_ra (um) at force F and speed omega."""
        rest = self.ra_unit * self.C * stage_factor * (F / self.F_ref) ** self.alpha * (omega / self.omega_ref) ** self.beta
        return self.v_ref * (target_ra / rest) ** (1.0 / self.gamma)


@dataclass(frozen=True)
class ProcessRates:
    """Rate constants of the removal process (units in the module docstring)."""

    preston: float
    relax_depth: float
    dust_per_um: float
    pickup_rate: float


class HoleBandGeometry:
    """A hole in the panel and the band of surface around its edge, in surface coords (x, s), m.

    ``shape`` is "square" (``size`` = side) or "circle" (``size`` = radius).
    """

    def __init__(self, shape: str, center: tuple[float, float], size: float):
        if shape not in ("square", "circle"):
            raise ValueError(f"unknown hole shape {shape!r}; valid: square, circle")
        self.shape = shape
        self.center = torch.tensor(center, dtype=torch.float32)
        self.size = float(size)

    def edge_distance(self, uv: torch.Tensor) -> torch.Tensor:
        """Signed distance (m) from points uv (..., 2) to the hole edge; negative inside the hole."""
        d = uv - self.center.to(uv.device)
        if self.shape == "circle":
            return torch.linalg.norm(d, dim=-1) - self.size
        h = self.size / 2
        q = d.abs() - h
        outside = torch.linalg.norm(torch.clamp(q, min=0.0), dim=-1)
        inside = torch.clamp(q.max(dim=-1).values, max=0.0)
        return outside + inside

    def offset_point(self, phase: torch.Tensor | float, offset: float) -> torch.Tensor:
        """Point (..., 2) on the closed curve at distance ``offset`` from the edge; phase in [0, 1)."""
        phase = torch.as_tensor(phase, dtype=torch.float32) % 1.0
        c = self.center
        if self.shape == "circle":
            ang = 2 * math.pi * phase
            r = self.size + offset
            return torch.stack([c[0] + r * torch.cos(ang), c[1] + r * torch.sin(ang)], dim=-1)
        # rounded square: 4 straight sides of length `side`, 4 quarter arcs of radius `offset`
        h = self.size / 2
        side, arc = self.size, 0.5 * math.pi * offset
        per = 4 * (side + arc)
        s = phase * per
        seg = torch.clamp((s // (side + arc)).long(), max=3)
        t = s - seg.float() * (side + arc)
        # side k runs counter-clockwise starting at the bottom side, then the corner arc after it
        on_side = t < side
        out = torch.zeros(*phase.shape, 2)
        # side start points and directions (counter-clockwise) for k = 0..3
        starts = torch.tensor([[-h, -h - offset], [h + offset, -h], [h, h + offset], [-h - offset, h]])
        dirs = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        corners = torch.tensor([[h, -h], [h, h], [-h, h], [-h, -h]])
        base_ang = torch.tensor([-0.5 * math.pi, 0.0, 0.5 * math.pi, math.pi])
        p_side = starts[seg] + dirs[seg] * t.unsqueeze(-1)
        ang = base_ang[seg] + (t - side) / max(offset, 1e-9)
        p_arc = corners[seg] + offset * torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)
        out = torch.where(on_side.unsqueeze(-1), p_side, p_arc)
        return out + c

    def perimeter(self, offset: float) -> float:
        """Length (m) of the offset curve."""
        if self.shape == "circle":
            return 2 * math.pi * (self.size + offset)
        return 4 * self.size + 2 * math.pi * offset


class SurfaceRegion:
    """Batched grid of surface cells in the band around one hole edge.

    Attributes: ``uv`` (M, 2) cell centres (m); ``edge_dist`` (M,) m; ``points`` (P,) indices of
    the measurement cells; state tensors ``ra``, ``depth``, ``dust``, ``dwell`` of shape (N, M).
    """

    def __init__(self, name: str, geometry: HoleBandGeometry, band: tuple[float, float], cell_size: float,
                 n_points: int, num_envs: int, device: torch.device | str = "cpu"):
        self.name = name
        self.geometry = geometry
        self.band = (float(band[0]), float(band[1]))
        self.device = torch.device(device)
        reach = geometry.size + band[1] + cell_size
        n = int(math.ceil(2 * reach / cell_size))
        ax = (torch.arange(n, dtype=torch.float32) + 0.5) * cell_size - n * cell_size / 2
        gx, gy = torch.meshgrid(ax, ax, indexing="ij")
        uv = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1) + geometry.center
        dist = geometry.edge_distance(uv)
        keep = (dist >= band[0]) & (dist <= band[1])
        self.uv = uv[keep].to(self.device)
        self.edge_dist = dist[keep].to(self.device)
        self.cell_size = cell_size
        self.points = self._measurement_points(n_points)
        m = self.uv.shape[0]
        self.num_envs = num_envs
        self.ra = torch.zeros(num_envs, m, device=self.device)
        self.ra0 = torch.zeros(num_envs, m, device=self.device)
        self.depth = torch.zeros(num_envs, m, device=self.device)
        self.dust = torch.zeros(num_envs, m, device=self.device)
        self.dust_made = torch.zeros(num_envs, m, device=self.device)
        self.dwell = torch.zeros(num_envs, m, device=self.device)
        self.eq_noise = torch.ones(num_envs, m, device=self.device)

    def _measurement_points(self, n_points: int) -> torch.Tensor:
        """Indices (P,) of the cells nearest to P evenly spaced points on the band centre line."""
        mid = 0.5 * (self.band[0] + self.band[1])
        phases = torch.arange(n_points, dtype=torch.float32) / n_points + 0.5 / n_points
        pts = self.geometry.offset_point(phases, mid).to(self.device)
        d = torch.cdist(pts, self.uv)
        return d.argmin(dim=1)

    @property
    def num_cells(self) -> int:
        return int(self.uv.shape[0])

    def reset(self, env_idx: torch.Tensor, ra0: torch.Tensor, eq_noise: torch.Tensor) -> None:
        """Fresh surface for envs ``env_idx``: initial Ra (n, M) um and Ra_eq noise factors (n, M)."""
        self.ra[env_idx] = ra0
        self.ra0[env_idx] = ra0
        self.eq_noise[env_idx] = eq_noise
        for t in (self.depth, self.dust, self.dust_made, self.dwell):
            t[env_idx] = 0.0

    def patch_weights(self, center_uv: torch.Tensor, radius: float) -> torch.Tensor:
        """(N, M) 0/1 weights of the cells whose centre lies under a disc of ``radius`` at center_uv (N, 2)."""
        d = torch.linalg.norm(self.uv.unsqueeze(0) - center_uv.unsqueeze(1), dim=-1)
        return (d <= radius).float()

    def polish(self, weights: torch.Tensor, ra_eq: torch.Tensor, F: torch.Tensor, omega: torch.Tensor,
               dt: float, rates: ProcessRates) -> None:
        """Advance cells under the disc. weights (N, M); ra_eq (N, 1) um; F (N,) N; omega (N,) rpm."""
        dh = rates.preston * torch.clamp(F, min=0.0) * torch.clamp(omega, min=0.0) * dt  # (N,)
        dh = dh.unsqueeze(1) * weights
        target = ra_eq * self.eq_noise
        self.ra = target + (self.ra - target) * torch.exp(-dh / rates.relax_depth)
        self.depth = self.depth + dh
        made = rates.dust_per_um * dh
        self.dust = self.dust + made
        self.dust_made = self.dust_made + made
        self.dwell = self.dwell + weights * dt

    def vacuum(self, weights: torch.Tensor, dt: float, rates: ProcessRates) -> None:
        """Remove dust under the nozzle; weights (N, M) in [0, 1]."""
        self.dust = self.dust * torch.exp(-rates.pickup_rate * dt * weights)

    # ---- measurements (N,) or (N, P) ----
    def coverage(self, min_dwell: float) -> torch.Tensor:
        return (self.dwell >= min_dwell).float().mean(dim=1)

    def ra_points(self) -> torch.Tensor:
        return self.ra[:, self.points]

    def dust_fraction(self) -> torch.Tensor:
        """Remaining / generated dust (N,); 0 where none was generated."""
        made = self.dust_made.sum(dim=1)
        return torch.where(made > 0, self.dust.sum(dim=1) / made.clamp(min=1e-12), torch.zeros_like(made))

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Everything needed to restore the surface (for env state save/load)."""
        return dict(ra=self.ra, ra0=self.ra0, depth=self.depth, dust=self.dust, dust_made=self.dust_made,
                    dwell=self.dwell, eq_noise=self.eq_noise)

    def load_state_tensors(self, state: dict[str, torch.Tensor]) -> None:
        for k, v in state.items():
            setattr(self, k, v.to(self.device).clone())


def smooth_field(uv: torch.Tensor, n: int, generator: torch.Generator, wavelength: float = 0.03) -> torch.Tensor:
    """A smooth random field (n, M) with unit-ish amplitude over cell centres uv (M, 2)."""
    k = 2 * math.pi / wavelength
    field = torch.zeros(n, uv.shape[0])
    for _ in range(3):
        ang = torch.rand(n, 1, generator=generator) * 2 * math.pi
        phase = torch.rand(n, 1, generator=generator) * 2 * math.pi
        kx, ky = k * torch.cos(ang), k * torch.sin(ang)
        field = field + torch.sin(kx * uv[:, 0] + ky * uv[:, 1] + phase)
    return field / math.sqrt(1.5)
