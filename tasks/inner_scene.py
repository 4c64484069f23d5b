"""Builders for the inner-cavity task's bodies: the cabin section, the loading stand, the fixture.

Section frame: origin at the centre of the section's bottom face, z up, +y toward the gripper arm.
The section is a free articulation of three links joined by fixed joints, so that contacts with
each can be told apart: ``section_body`` (base plate, cavity walls, handle, support pad, fork lug),
``section_chamfer`` (the four bevels along the inner rim) and ``section_boss`` (the
replaceable assembly boss in the cavity centre). All numbers come from the ``[section]`` and
``[fixture]`` tables of ``tasks/data/inner.toml``; lengths in m.
"""

from __future__ import annotations

import hashlib
import math

import sapien

from srdp_bench.atomic_io import atomic_write_text

from .robots import cache_dir, render_device_available
from .scene_common import add_vertical_mount_link

BODY_COLOR = [0.70, 0.72, 0.76, 1.0]
BOSS_COLOR = [0.80, 0.62, 0.30, 1.0]
CHAMFER_COLOR = [0.55, 0.58, 0.62, 1.0]
FIXTURE_COLOR = [0.35, 0.37, 0.40, 1.0]


def _box(link, centre, half, color, density: float, q=(1.0, 0.0, 0.0, 0.0), visuals: bool = False) -> None:
    pose = sapien.Pose(list(centre), list(q))
    link.add_box_collision(pose, half_size=list(half), density=density)
    if visuals:
        link.add_box_visual(pose, half_size=list(half), material=sapien.render.RenderMaterial(base_color=color))


def section_body_boxes(sec: dict) -> list[tuple[list[float], list[float]]]:
    """(centre, half size) boxes of the section body: base, walls (notched under the bevels), handle, pad, lug."""
    H, t, top, o = sec["outer_half"], sec["base_thickness"], sec["wall_top"], sec["opening_half"]
    run, drop, rec = sec["bevel_run"], sec["bevel_drop"], sec["bevel_recess"]
    w = H - o                     # wall thickness
    boxes = [([0.0, 0.0, t / 2], [H, H, t / 2])]
    # The wall boxes stop ``rec`` short of the bevel's two edges, so no box corner lies in the bevel
    # plane (a disc on the bevel overhanging an edge would touch it): the bevel is a raised lip.
    low_h = (top - drop - rec - t) / 2    # full-thickness wall below the bevel
    up_w = (w - run) / 2                  # wall top strip outside the bevel
    up_c, up_h = top - drop / 2 - rec / 2, (drop - rec) / 2
    for sy in (-1, 1):
        boxes.append(([0.0, sy * (o + w / 2), t + low_h], [H, w / 2, low_h]))
        boxes.append(([0.0, sy * (o + run + up_w), up_c], [H, up_w, up_h]))
    for sx in (-1, 1):
        boxes.append(([sx * (o + w / 2), 0.0, t + low_h], [w / 2, o, low_h]))
        boxes.append(([sx * (o + run + up_w), 0.0, up_c], [up_w, o, up_h]))
    boxes.append((list(sec["handle_center"]), list(sec["handle_half"])))
    px, py = sec["pad_center"]
    hx, hy = sec["pad_half"]
    boxes.append(([px, py, sec["pad_top"] / 2 + 0.01], [hx, hy, sec["pad_top"] / 2 - 0.01]))   # pad on its bracket
    (y0, y1), (z0, z1) = sec["lug_y"], sec["lug_z"]
    sw, tw, end = sec["lug_slot_half"], sec["lug_tine_half"], sec["lug_slot_end"]
    for sx in (-1, 1):   # two tines beside the slot
        boxes.append(([sx * (sw + tw / 2), 0.5 * (y0 + y1), 0.5 * (z0 + z1)], [tw / 2, 0.5 * (y1 - y0), 0.5 * (z1 - z0)]))
    boxes.append(([0.0, 0.5 * (end + y1), 0.5 * (z0 + z1)], [sw, 0.5 * (y1 - end), 0.5 * (z1 - z0)]))   # slot end
    return boxes


def chamfer_boxes(sec: dict) -> list[tuple[list[float], list[float], list[float]]]:
    """(centre, quaternion wxyz, half size) of the four bevel boxes; each top face is a bevel."""
    o, top, run, drop = sec["opening_half"], sec["wall_top"], sec["bevel_run"], sec["bevel_drop"]
    width = math.hypot(run, drop)
    depth = 0.004                                   # box thickness behind the bevel face
    c = o + run / 2                                 # bevel centre line offset from the cavity centre
    z = top - drop / 2
    h, v = run / width, drop / width                # vertical and horizontal components of the normal
    out = []
    length = o + run                                # half length, meeting the neighbours at the corners
    for (sx, sy), along_x in (((0, -1), True), ((1, 0), False), ((0, 1), True), ((-1, 0), False)):
        nx, ny, nz = -sx * v, -sy * v, h             # the wall at (sx, sy) faces the cavity centre
        centre = [sx * c - nx * depth / 2, sy * c - ny * depth / 2, z - nz * depth / 2]
        # rotate the box's +z onto the bevel normal: about x for edges along x, about y otherwise
        if along_x:
            ang = math.atan2(-ny, nz)
            q = [math.cos(ang / 2), math.sin(ang / 2), 0.0, 0.0]
            half = [length, width / 2, depth / 2]
        else:
            ang = math.atan2(nx, nz)
            q = [math.cos(ang / 2), 0.0, math.sin(ang / 2), 0.0]
            half = [width / 2, length, depth / 2]
        out.append((centre, q, half))
    return out


def build_section(scene, sec: dict, name: str = "section"):
    """The cabin section as a free articulation (body root + fixed chamfer and boss links)."""
    visuals = render_device_available()
    builder = scene.create_articulation_builder()
    builder.set_name(name)
    builder.initial_pose = sapien.Pose([0.0, 0.0, 0.5])
    body = builder.create_link_builder()
    body.set_name(f"{name}_body")
    boxes = section_body_boxes(sec)
    vol = sum(8 * h[0] * h[1] * h[2] for _, h in boxes)
    density = 0.85 * sec["mass"] / vol
    for c, h in boxes:
        _box(body, c, h, BODY_COLOR, density, visuals=visuals)
    chamfer = builder.create_link_builder(body)
    chamfer.set_name(f"{name}_chamfer")
    chamfer.set_joint_name(f"{name}_chamfer_joint")
    chamfer.set_joint_properties("fixed", limits=[], pose_in_parent=sapien.Pose(), pose_in_child=sapien.Pose())
    cboxes = chamfer_boxes(sec)
    cvol = sum(8 * h[0] * h[1] * h[2] for _, _, h in cboxes)
    for c, q, h in cboxes:
        _box(chamfer, c, h, CHAMFER_COLOR, 0.05 * sec["mass"] / cvol, q=q, visuals=visuals)
    boss = builder.create_link_builder(body)
    boss.set_name(f"{name}_boss")
    boss.set_joint_name(f"{name}_boss_joint")
    boss.set_joint_properties("fixed", limits=[], pose_in_parent=sapien.Pose(), pose_in_child=sapien.Pose())
    b, t, top = sec["boss_half"], sec["base_thickness"], sec["boss_top"]
    _box(boss, [0.0, 0.0, 0.5 * (t + top)], [b, b, 0.5 * (top - t)], BOSS_COLOR,
         0.10 * sec["mass"] / (8 * b * b * 0.5 * (top - t)), visuals=visuals)
    return builder.build(name=name, fix_root_link=False)


def build_stand(scene, position, height: float, half: float, name: str = "loading_stand"):
    """Static loading stand: a square column whose top is ``height`` above the floor."""
    b = scene.create_actor_builder()
    pose = sapien.Pose([0, 0, height / 2])
    b.add_box_collision(pose, half_size=[half, half, height / 2])
    if render_device_available():
        b.add_box_visual(pose, half_size=[half, half, height / 2],
                         material=sapien.render.RenderMaterial(base_color=FIXTURE_COLOR))
    b.initial_pose = sapien.Pose([position[0], position[1], 0.0])
    return b.build_static(name=name)


def build_fixture(scene, fix: dict, sec: dict, position, top: float, cradle_mass: float, name: str = "fixture"):
    """Workstation fixture: static block + cradle plate with corner locators on a prismatic (world z) mount.

    The cradle's top is at ``top`` (world z) at rest; the cradle weighs ``cradle_mass`` kg. The caller
    sets the mount drive.
    """
    visuals = render_device_available()
    builder = scene.create_articulation_builder()
    builder.set_name(name)
    builder.initial_pose = sapien.Pose([position[0], position[1], 0.0])
    root = builder.create_link_builder()
    root.set_name(f"{name}_base")
    bh = fix["base_height"]
    _box(root, [0, 0, bh / 2], [fix["cradle_half"], fix["cradle_half"], bh / 2], FIXTURE_COLOR, 1000.0, visuals=visuals)
    cradle = add_vertical_mount_link(builder, root, f"{name}_cradle", f"{name}_mount_joint")
    ct, ch = fix["cradle_thickness"], fix["cradle_half"]
    lh, ls, lead = fix["locator_height"], fix["locator_size"], fix["locator_lead_in"]
    inner = sec["outer_half"] + fix["locator_clearance"]
    # L-shaped corner locators, each leg a block whose top edge toward the section carries a 45 deg
    # lead-in chamfer (as on real fixture locators: a part set down within the lead-in slides into place)
    section = [(0.0, 0.0), (0.0, lh - lead), (lead, lh), (ls, lh), (ls, 0.0)]   # (out from the section, up)
    prisms = []
    for sx in (-1, 1):
        for sy in (-1, 1):            # at each corner one leg faces the section's x side, one its y side
            prisms.append(_locator_leg(section, 0, sx, inner, sorted((sy * (inner - 2 * ls), sy * inner)), top))
            prisms.append(_locator_leg(section, 1, sy, inner, sorted((sx * (inner - 2 * ls), sx * inner)), top))
    plate_vol = 8 * ch * ch * ct / 2
    leg_area = ls * lh - lead * lead / 2
    vol = plate_vol + len(prisms) * leg_area * 2 * ls
    _box(cradle, [0, 0, top - ct / 2], [ch, ch, ct / 2], FIXTURE_COLOR, cradle_mass / vol, visuals=visuals)
    for path in prisms:
        cradle.add_convex_collision_from_file(str(path), density=cradle_mass / vol)
        if visuals:
            cradle.add_visual_from_file(str(path), material=sapien.render.RenderMaterial(base_color=FIXTURE_COLOR))
    return builder.build(name=name, fix_root_link=True)


def _locator_leg(section, axis: int, side: int, inner: float, span: tuple[float, float], top: float):
    """OBJ file (cached) of one locator leg: the (out, up) ``section`` polygon extruded over ``span``
    along the other horizontal axis; ``axis`` 0 = the leg faces the section's x side, ``side`` its sign."""
    verts = []
    for w in span:
        for u, z in section:
            d = side * (inner + u)
            verts.append((d, w, top + z) if axis == 0 else (w, d, top + z))
    n = len(section)
    faces = [[1 + k for k in range(n)], [n + 1 + k for k in reversed(range(n))]]
    faces += [[1 + k, 1 + (k + 1) % n, n + 1 + (k + 1) % n, n + 1 + k] for k in range(n)]
    text = "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts)
    text += "".join("f " + " ".join(str(i) for i in f) + "\n" for f in faces)
    path = cache_dir() / f"locator_{hashlib.sha1(text.encode()).hexdigest()[:16]}.obj"
    if not path.exists():                    # the name is a content hash
        atomic_write_text(path, text)
    return path
