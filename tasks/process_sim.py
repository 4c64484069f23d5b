"""True polishing-process simulation: surface cells with roughness, removed depth and dust.

This is the simulator's ground truth. Policies never see it; they may only use the calibrated
model in ``srdp_bench`` that is fitted from calibration runs.

Model (per cell, per control step of length dt, for the cells under the disc):
    Ra_eq   = ra_unit * C_s * (F/F_ref)^alpha * (omega/omega_ref)^beta * (v/v_ref)^gamma * noise_cell
    dh      = gain * preston * F * omega * dt                removed depth, um (Preston-like; gain = the
                                                             region's removal_gain, 1 on flat faces)
    Ra     <- Ra_eq + (Ra - Ra_eq) * exp(-dh / (gain * relax_depth))   roughness relaxes with removal
    depth  += dh;  dust += dust_per_um * dh;  dwell += dt
F, omega and v are the *achieved* normal force (N), spindle speed (rpm) and feed (m/s).
Dust under the vacuum nozzle decays as dust <- dust * exp(-pickup_rate * dt).
All state is batched: tensors of shape (N, M) for N envs and M cells.

One module, over 400 lines, because the law, the rates, the region geometries and the cell model
are one model of the process (its ground truth), read together.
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

    @classmethod
    def from_process(cls, process: dict) -> "RoughnessLaw":
        """The nominal law of a task file's ``[process]`` section."""
        p = process
        return cls(p["C"], p["alpha"], p["beta"], p["gamma"], p["F_ref"], p["omega_ref"], p["v_ref"], p["ra_unit"])

    def ra_eq(self, F, omega, v, C=None, alpha=None, beta=None, gamma=None):
        """Equilibrium roughness (um) for force F (N), speed omega (rpm), feed v (m/s); broadcasts.
        Plain numbers in, a float out (in double precision, without tensors: the harness's monitor
        calls this every step); otherwise tensors."""
        C = self.C if C is None else C
        alpha = self.alpha if alpha is None else alpha
        beta = self.beta if beta is None else beta
        gamma = self.gamma if gamma is None else gamma
        eps = 1e-6
        if all(isinstance(x, (int, float)) for x in (F, omega, v)):
            Fn, wn, vn = max(F / self.F_ref, eps), max(omega / self.omega_ref, eps), max(v / self.v_ref, eps)
        else:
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

    def measurement_uv(self, n_points: int, band: tuple[float, float]) -> torch.Tensor:
        """(P, 2) evenly spaced points on the band's centre line."""
        phases = torch.arange(n_points, dtype=torch.float32) / n_points + 0.5 / n_points
        return self.offset_point(phases, 0.5 * (band[0] + band[1]))


class SquareTopGeometry:
    """The flat square top of a boss in its own surface coords (x, y), m; ``size`` = half side.

    ``edge_distance`` is the signed distance *into* the square (positive inside), so a band
    ``[a, b]`` selects the cells at least ``a`` inside the edge.
    """

    def __init__(self, center: tuple[float, float], half_side: float):
        self.center = torch.tensor(center, dtype=torch.float32)
        self.size = float(half_side)

    def edge_distance(self, uv: torch.Tensor) -> torch.Tensor:
        q = (uv - self.center.to(uv.device)).abs() - self.size
        outside = torch.linalg.norm(torch.clamp(q, min=0.0), dim=-1)
        inside = torch.clamp(q.max(dim=-1).values, max=0.0)
        return -(outside + inside)

    def measurement_uv(self, n_points: int, band: tuple[float, float]) -> torch.Tensor:
        """(P, 2) points of a k x k grid over the top (k = ceil(sqrt(P)), first P in raster order)."""
        k = int(math.ceil(math.sqrt(n_points)))
        ax = (torch.arange(k, dtype=torch.float32) + 0.5) / k * 2 - 1
        gx, gy = torch.meshgrid(ax, ax, indexing="ij")
        pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)[:n_points]
        return self.center + 0.8 * self.size * pts


class RimChamferGeometry:
    """The chamfer along the four inner edges of a square cavity opening (section frame, m).

    Each bevel runs from the rim top, ``run`` outside the opening, down to the cavity wall, ``drop``
    below the rim; its centre line is at height ``rim_z - drop / 2``, ``run / 2`` outside the
    opening. Coordinates are 3-D local points; ``edge_distance`` is the distance from a point to
    the nearest bevel centre line (within its span), so a band ``[0, b]`` is a strip along it.
    ``normals`` (4, 3): each bevel's outward (into the cavity, up) unit normal; ``directions``
    (4, 3): the edge directions, counter-clockwise seen from above.
    """

    def __init__(self, opening_half: float, run: float, drop: float, rim_z: float, span: float,
                 points_per_edge: tuple[int, ...] = (3, 2, 3, 2), point_spread: float = 0.5):
        self.points_per_edge, self.point_spread = tuple(points_per_edge), float(point_spread)
        self.size = float(opening_half)
        self.run, self.drop, self.rim_z, self.span = float(run), float(drop), float(rim_z), float(span)
        c = opening_half + run / 2
        z = rim_z - drop / 2
        L = math.hypot(run, drop)
        h, v = run / L, drop / L   # normal components: vertical (from the run), horizontal (from the drop)
        # edge k: centre line point, direction, bevel normal (edges at -y, +x, +y, -x)
        self.centers = torch.tensor([[0.0, -c, z], [c, 0.0, z], [0.0, c, z], [-c, 0.0, z]])
        self.directions = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
        self.normals = torch.tensor([[0.0, v, h], [-v, 0.0, h], [0.0, -v, h], [v, 0.0, h]])
        self.width = L   # m, bevel face width across the edge

    def _along(self, p: torch.Tensor):
        """Per-edge offsets of points p (..., 3): along-edge coordinate (..., 4), distance to line (..., 4)."""
        d = p.unsqueeze(-2) - self.centers.to(p.device)
        t = (d * self.directions.to(p.device)).sum(-1)
        tc = t.clamp(-self.span, self.span)
        nearest = self.centers.to(p.device) + tc.unsqueeze(-1) * self.directions.to(p.device)
        return t, torch.linalg.norm(p.unsqueeze(-2) - nearest, dim=-1)

    def nearest_edge(self, p: torch.Tensor) -> torch.Tensor:
        """(...,) index of the bevel nearest to points p (..., 3)."""
        return self._along(p)[1].argmin(dim=-1)

    def edge_distance(self, p: torch.Tensor) -> torch.Tensor:
        return self._along(p)[1].min(dim=-1).values

    def measurement_uv(self, n_points: int, band) -> torch.Tensor:
        """(P, 3) measurement locations: ``points_per_edge[k]`` evenly spaced over the central
        ``point_spread`` of edge k's span (P must equal their sum)."""
        if sum(self.points_per_edge) != n_points:
            raise ValueError(f"points_per_edge {self.points_per_edge} does not sum to n_points={n_points}")
        pts = []
        for k, m in enumerate(self.points_per_edge):
            half = self.point_spread * self.span
            for t in torch.linspace(-half, half, m) if m > 1 else torch.zeros(1):
                pts.append(self.centers[k] + t * self.directions[k])
        return torch.stack(pts)

    def cells(self, spacing: float) -> torch.Tensor:
        """(M, 3) cell centres along the four centre lines, in loop order."""
        n = int(round(2 * self.span / spacing)) + 1
        t = torch.linspace(-self.span, self.span, n)
        return torch.cat([self.centers[k] + t.unsqueeze(-1) * self.directions[k] for k in range(4)], dim=0)

    def point(self, edge: int, t: float, height: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Point (1, 3) on bevel ``edge`` at along-edge coordinate t (m), lifted ``height`` along its
        normal, and the normal (1, 3)."""
        n = self.normals[edge]
        return (self.centers[edge] + t * self.directions[edge] + height * n).unsqueeze(0), n.unsqueeze(0)


class SurfaceRegion:
    """Batched grid of surface cells in the band around one hole edge.

    Attributes: ``uv`` (M, 2) cell centres (m); ``edge_dist`` (M,) m; ``points`` (P,) indices of
    the measurement cells; state tensors ``ra``, ``depth``, ``dust``, ``dwell`` of shape (N, M).
    """

    removal_gain = 1.0   # removal relative to a flat face at equal force and speed

    def __init__(self, name: str, geometry, band: tuple[float, float], cell_size: float,
                 n_points: int, num_envs: int, device: torch.device | str = "cpu", cells: torch.Tensor | None = None):
        """Cells: a ``cell_size`` grid around a planar geometry (HoleBandGeometry, SquareTopGeometry),
        kept where ``band[0] <= edge_distance <= band[1]``; or the given ``cells`` (M, k)."""
        self.name = name
        self.geometry = geometry
        self.band = (float(band[0]), float(band[1]))
        self.device = torch.device(device)
        if cells is None:
            reach = geometry.size + band[1] + cell_size
            n = int(math.ceil(2 * reach / cell_size))
            ax = (torch.arange(n, dtype=torch.float32) + 0.5) * cell_size - n * cell_size / 2
            gx, gy = torch.meshgrid(ax, ax, indexing="ij")
            cells = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1) + geometry.center
        dist = geometry.edge_distance(cells)
        keep = (dist >= band[0]) & (dist <= band[1])
        self.uv = cells[keep].to(self.device)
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
        """Indices (P,) of the cells nearest to the geometry's P measurement points."""
        if not hasattr(self.geometry, "measurement_uv"):   # cells in loop order: evenly spaced along it
            m = self.uv.shape[0]
            return ((torch.arange(n_points, dtype=torch.float32) + 0.5) * m / n_points).long().to(self.device)
        pts = self.geometry.measurement_uv(n_points, self.band).to(self.device)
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
        dh = self.removal_gain * rates.preston * torch.clamp(F, min=0.0) * torch.clamp(omega, min=0.0) * dt  # (N,)
        dh = dh.unsqueeze(1) * weights
        target = ra_eq * self.eq_noise
        # the surface texture relaxes per unit of *ordinary* removal: a region whose removal is
        # concentrated (removal_gain > 1) loses depth faster without re-texturing faster
        self.ra = target + (self.ra - target) * torch.exp(-(dh / self.removal_gain) / rates.relax_depth)
        self.depth = self.depth + dh
        made = rates.dust_per_um * dh
        self.dust = self.dust + made
        self.dust_made = self.dust_made + made
        self.dwell = self.dwell + weights * dt

    def finish_as_passed(self, env_mask: torch.Tensor, params: dict) -> None:
        """Leave envs ``env_mask`` (N,) bool as a passed stage on this region leaves it, without
        simulating it (a skipped stage of a simplified workflow): every cell worked for at least
        ``params["min_dwell"]`` s and at Ra ``params["target_ra"]`` um. Depth and dust are left as
        they are (removal is not simulated)."""
        m = env_mask.to(self.device).unsqueeze(1)
        self.dwell = torch.where(m, self.dwell.clamp(min=float(params["min_dwell"])), self.dwell)
        self.ra = torch.where(m, torch.full_like(self.ra, float(params["target_ra"])), self.ra)

    def vacuum(self, weights: torch.Tensor, dt: float, rates: ProcessRates) -> None:
        """Remove dust under the nozzle; weights (N, M) in [0, 1]."""
        self.dust = self.dust * torch.exp(-rates.pickup_rate * dt * weights)

    # ---- measurements (N,) or (N, P) ----
    def coverage(self, min_dwell: float) -> torch.Tensor:
        return (self.dwell >= min_dwell).float().mean(dim=1)

    def ra_points(self) -> torch.Tensor:
        return self.ra[:, self.points]

    def finish_map(self, min_dwell: float, n_bins: int) -> torch.Tensor:
        """(N, n_bins) processed fraction (cells with at least ``min_dwell`` s of contact) per angular
        sector of the region about its geometry's centre: what a camera sees as the polished area.
        Sectors holding no cell read 0."""
        if getattr(self, "_bins", None) is None or self._bins[0] != n_bins:
            centre = getattr(self.geometry, "center", torch.zeros(2))[:2].to(self.device)
            rel = self.uv[:, :2] - centre
            ang = torch.atan2(rel[:, 1], rel[:, 0])
            idx = ((ang + math.pi) / (2 * math.pi) * n_bins).long().clamp(0, n_bins - 1)
            count = torch.zeros(n_bins, device=self.device).index_add_(0, idx, torch.ones_like(ang))
            self._bins = (n_bins, idx, count.clamp(min=1))
        _, idx, count = self._bins
        done = (self.dwell >= min_dwell).float()
        return torch.zeros(self.num_envs, n_bins, device=self.device).index_add_(1, idx, done) / count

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


class ChamferRegion(SurfaceRegion):
    """A chamfer strip whose cells also carry a burr and a chamfer width.

    Removal first takes the burr off, then widens the bevel:
        burr  = max(burr0 - depth, 0)                                  um
        width = width0 + width_per_um * max(depth - burr0, 0)          mm
    ``removal_gain`` scales the Preston removal (a narrow bevel concentrates the disc's pressure);
    roughness relaxes with the unscaled removal, as on a flat face.
    """

    def __init__(self, name: str, geometry, band, cell_size: float, n_points: int, num_envs: int, device,
                 cells: torch.Tensor, removal_gain: float, width_per_um: float):
        super().__init__(name, geometry, band, cell_size, n_points, num_envs, device, cells=cells)
        self.removal_gain = float(removal_gain)
        self.width_per_um = float(width_per_um)
        m = self.num_cells
        self.burr0 = torch.zeros(num_envs, m, device=self.device)
        self.width0 = torch.zeros(num_envs, m, device=self.device)

    def set_initial_edge(self, env_idx, burr0: torch.Tensor, width0: torch.Tensor) -> None:
        """Initial burr heights (n, M) um and chamfer widths (n, M) mm for envs ``env_idx``."""
        self.burr0[env_idx] = burr0
        self.width0[env_idx] = width0

    def burr(self) -> torch.Tensor:
        """(N, M) residual burr height, um."""
        return (self.burr0 - self.depth).clamp(min=0.0)

    def width(self) -> torch.Tensor:
        """(N, M) chamfer width, mm."""
        return self.width0 + self.width_per_um * (self.depth - self.burr0).clamp(min=0.0)

    def width_points(self) -> torch.Tensor:
        """(N, P) chamfer width at the measurement locations, mm."""
        return self.width()[:, self.points]

    def finish_as_passed(self, env_mask: torch.Tensor, params: dict) -> None:
        """As :meth:`SurfaceRegion.finish_as_passed`, and the burrs removed with every cell's
        chamfer at the middle of ``params["width_band"]`` mm (at least its current width): the
        depth that takes."""
        super().finish_as_passed(env_mask, params)
        lo, hi = params["width_band"]
        depth = self.burr0 + ((0.5 * (lo + hi) - self.width0) / self.width_per_um).clamp(min=0.0)
        m = env_mask.to(self.device).unsqueeze(1)
        self.depth = torch.where(m, torch.maximum(self.depth, depth), self.depth)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return dict(super().state_tensors(), burr0=self.burr0, width0=self.width0)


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
