"""Scene-building pieces both tasks use."""

from __future__ import annotations

import math

import sapien

MOUNT_TRAVEL = 0.03   # m, travel of a compliant mount either way


def add_vertical_mount_link(builder, parent, link_name: str, joint_name: str):
    """A link on a prismatic joint along world z under ``parent`` (the compliant mount); the caller
    sets the joint's drive (stiffness, damping) after loading. Returns the link builder."""
    link = builder.create_link_builder(parent)
    link.set_name(link_name)
    # the prismatic axis is the joint frame's x axis; rotate it onto world z
    q_x_to_z = [math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0]
    link.set_joint_name(joint_name)
    link.set_joint_properties("prismatic", limits=[[-MOUNT_TRAVEL, MOUNT_TRAVEL]], pose_in_parent=sapien.Pose(q=q_x_to_z),
                              pose_in_child=sapien.Pose(q=q_x_to_z), friction=0.0, damping=0.0)
    return link
