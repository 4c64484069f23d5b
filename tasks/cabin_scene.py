"""Builders for the coating task's bodies: curved cabin panel on a compliant mount, holder, vacuum.

Cabin frame: origin at the panel apex, z the outward normal there, x along the straight direction,
y along the curved direction. The top surface is the cylinder  y^2 + (z + R)^2 = R^2  (R = panel
radius), parametrised by surface coordinates (u, s) = (x, arc length along y). All lengths in m.
"""

from __future__ import annotations

import math

import numpy as np
import sapien
import torch

from .robots import render_device_available
from .scene_common import add_vertical_mount_link

PANEL_COLOR = [0.78, 0.80, 0.72, 1.0]
PAD_COLOR = [0.25, 0.25, 0.28, 1.0]
VACUUM_COLOR = [0.85, 0.35, 0.15, 1.0]
HOLDER_COLOR = [0.4, 0.4, 0.45, 1.0]


def _q_about_x(angle: float) -> list[float]:
    return [math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]


def _strip_edges(lo: float, hi: float, fine_lo: float, fine_hi: float, fine: float, coarse: float,
                 breaks: tuple[float, ...] = ()) -> list[float]:
    """Strip boundaries along s: ``fine`` spacing inside [fine_lo, fine_hi], ``coarse`` outside,
    with a boundary at every value in ``breaks`` (e.g. a square hole's edges)."""
    stops = sorted({fine_lo, *breaks, hi})
    edges = [lo]
    while edges[-1] < hi - 1e-9:
        s = edges[-1]
        step = fine if fine_lo - 1e-9 <= s < fine_hi else coarse
        nxt = min(s + step, hi)
        for stop in stops:
            if s + 1e-9 < stop < nxt:
                nxt = stop
                break
        edges.append(nxt)
    return edges


def panel_boxes(panel: dict) -> list[tuple[list[float], list[float], list[float]]]:
    """Collision boxes (centre, quaternion wxyz, half sizes) in the cabin frame for the panel with holes.

    Strips run along x. Strip boundaries fall on the square hole's edges, so its collision opening is
    exact; across the circular hole each strip's opening is the chord at the strip's far side, so the
    collision opening lies inside the true circle and a tool kept outside the circle never drops in.
    """
    R, t = panel["radius"], panel["thickness"]
    (x0, x1), (y0, y1) = panel["x_range"], panel["y_range"]
    sq_c, sq_h = panel["square_center"], panel["square_side"] / 2
    ci_c, ci_r = panel["circle_center"], panel["circle_radius"]
    fine_lo = min(sq_c[1] - sq_h, ci_c[1] - ci_r) - 0.002
    fine_hi = max(sq_c[1] + sq_h, ci_c[1] + ci_r) + 0.002
    edges = _strip_edges(y0, y1, fine_lo, fine_hi, panel["strip_width"], panel["coarse_strip_width"],
                         breaks=(sq_c[1] - sq_h, sq_c[1] + sq_h))
    boxes = []
    for a, b in zip(edges[:-1], edges[1:]):
        gaps = []
        if a >= sq_c[1] - sq_h - 1e-9 and b <= sq_c[1] + sq_h + 1e-9:
            gaps.append((sq_c[0] - sq_h, sq_c[0] + sq_h))
        far = max(abs(a - ci_c[1]), abs(b - ci_c[1]))
        if far < ci_r:
            w = math.sqrt(ci_r**2 - far**2)
            gaps.append((ci_c[0] - w, ci_c[0] + w))
        runs, start = [], x0
        for g0, g1 in sorted(gaps):
            if g0 > start:
                runs.append((start, g0))
            start = max(start, g1)
        if start < x1:
            runs.append((start, x1))
        th = 0.5 * (a + b) / R
        normal = np.array([0.0, math.sin(th), math.cos(th)])
        surf = np.array([0.0, R * math.sin(th), R * math.cos(th) - R])
        for r0, r1 in runs:
            centre = surf - normal * t / 2
            centre[0] = 0.5 * (r0 + r1)
            boxes.append((centre.tolist(), _q_about_x(-th), [0.5 * (r1 - r0), 0.5 * (b - a) + 1e-4, t / 2]))
    return boxes


def build_cabin(scene, panel: dict, mount: dict, name: str = "cabin"):
    """The cabin section as a fixed-root articulation: ``mount`` root + prismatic (world z) ``cabin`` link.

    Returns the ManiSkill Articulation. The prismatic joint's drive (stiffness/damping from ``mount``)
    is configured by the caller after loading.
    """
    visuals = render_device_available()
    builder = scene.create_articulation_builder()
    builder.set_name(name)
    builder.initial_pose = sapien.Pose([0, 0, 0.2])
    root = builder.create_link_builder()
    root.set_name(f"{name}_mount")
    root.add_box_collision(sapien.Pose([0, 0, -0.15]), half_size=[0.04, 0.04, 0.02], density=500)
    link = add_vertical_mount_link(builder, root, f"{name}_body", f"{name}_mount_joint")
    boxes = panel_boxes(panel)
    vol = sum(8 * h[0] * h[1] * h[2] for _, _, h in boxes)
    density = 0.75 * mount["mass"] / max(vol, 1e-9)
    for c, q, h in boxes:
        link.add_box_collision(sapien.Pose(c, q), half_size=h, density=density)
        if visuals:
            link.add_box_visual(sapien.Pose(c, q), half_size=h, material=sapien.render.RenderMaterial(base_color=PANEL_COLOR))
    px, py = panel["pad_center"]
    sx, sy, sz = panel["pad_size"]
    top = panel["pad_top_z"]
    pad_pose = sapien.Pose([px, py, top - sz / 2])
    pad_density = 0.25 * mount["mass"] / (sx * sy * sz * 2)
    link.add_box_collision(pad_pose, half_size=[sx / 2, sy / 2, sz / 2], density=pad_density)
    y_edge = panel["y_range"][1]
    br_len = py + sy / 2 - y_edge + 0.01
    bracket = sapien.Pose([px, y_edge - 0.01 + br_len / 2, top - sz - 0.005])
    link.add_box_collision(bracket, half_size=[sx / 2, br_len / 2, 0.005], density=pad_density)
    if visuals:
        mat = sapien.render.RenderMaterial(base_color=PAD_COLOR)
        link.add_box_visual(pad_pose, half_size=[sx / 2, sy / 2, sz / 2], material=mat)
        link.add_box_visual(bracket, half_size=[sx / 2, br_len / 2, 0.005], material=mat)
    return builder.build(name=name, fix_root_link=True)


def build_holder(scene, height: float, position, name: str = "vacuum_holder"):
    """Static plinth (0.12 x 0.12 m) at ``position`` (world, m) whose top is ``height`` above its base."""
    b = scene.create_actor_builder()
    half = [0.06, 0.06, height / 2]
    b.add_box_collision(sapien.Pose([0, 0, height / 2]), half_size=half)
    if render_device_available():
        b.add_box_visual(sapien.Pose([0, 0, height / 2]), half_size=half,
                         material=sapien.render.RenderMaterial(base_color=HOLDER_COLOR))
    b.initial_pose = sapien.Pose(list(position))
    return b.build_static(name=name)


def build_vacuum(scene, cfg: dict, name: str = "vacuum"):
    """Hand-held vacuum cleaner: body box (nozzle at its bottom = actor origin) with a handle on top."""
    b = scene.create_actor_builder()
    bx, by, bz = cfg["body_size"]
    hx, hy, hz = cfg["handle_size"]
    body = sapien.Pose([0, 0, bz / 2])
    handle = sapien.Pose([0, 0, bz + hz / 2])
    density = cfg["mass"] / (bx * by * bz + hx * hy * hz)
    b.add_box_collision(body, half_size=[bx / 2, by / 2, bz / 2], density=density)
    b.add_box_collision(handle, half_size=[hx / 2, hy / 2, hz / 2], density=density)
    if render_device_available():
        mat = sapien.render.RenderMaterial(base_color=VACUUM_COLOR)
        b.add_box_visual(body, half_size=[bx / 2, by / 2, bz / 2], material=mat)
        b.add_box_visual(handle, half_size=[hx / 2, hy / 2, hz / 2], material=mat)
    b.initial_pose = sapien.Pose([0, 0.5, 0.3])
    return b.build(name=name)


def surface_coords(p_cabin: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface coordinates (..., 2) = (u, s) and height above the surface (...,) of cabin-frame points."""
    y, zr = p_cabin[..., 1], p_cabin[..., 2] + radius
    th = torch.atan2(y, zr)
    uv = torch.stack([p_cabin[..., 0], radius * th], dim=-1)
    return uv, torch.sqrt(y**2 + zr**2) - radius


def surface_point(uv: torch.Tensor, radius: float, height: float | torch.Tensor = 0.0):
    """Cabin-frame point (..., 3) at surface coords uv (..., 2) lifted by ``height``, and the normal (..., 3)."""
    th = uv[..., 1] / radius
    n = torch.stack([torch.zeros_like(th), torch.sin(th), torch.cos(th)], dim=-1)
    r = radius + torch.as_tensor(height)
    p = torch.stack([uv[..., 0], r * torch.sin(th), r * torch.cos(th) - radius], dim=-1)
    return p, n
