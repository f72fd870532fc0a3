"""Scene and body geometry for episode logs: Box, Cylinder and Mesh primitives, and their
conversion from MuJoCo geoms (the static scene at its world pose; a body's visible geoms in the
body's frame, for entities that move with the body). envs/episode_writer.py turns them into
Foxglove entities and re-exports these names.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

# --------------------------------------------------------------------------------------------
# Scene primitives (static context: table, rack, shelf) and gripper markers.
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Box:
    """A box; sizes are half extents, as in MuJoCo's `size` for box geoms.

    Attributes:
      name: entity id shown in Foxglove.
      T_world_box: (4, 4) pose of the box centre.
      half_extents_m: (3,) half sizes along the box axes, metres.
      color: (r, g, b[, a]) in [0, 1].
    """

    name: str
    T_world_box: np.ndarray
    half_extents_m: tuple[float, float, float]
    color: tuple[float, ...] = (0.6, 0.45, 0.3, 1.0)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A cylinder along its local z axis (MuJoCo: size = (radius, half_length)).

    Attributes:
      name: entity id.
      T_world_cyl: (4, 4) pose of the cylinder centre, axis along local z.
      radius_m, half_length_m: metres.
      color: (r, g, b[, a]).
      capsule: if True, hemispherical caps are added (a capsule approximation).
    """

    name: str
    T_world_cyl: np.ndarray
    radius_m: float
    half_length_m: float
    color: tuple[float, ...] = (0.5, 0.5, 0.55, 1.0)
    capsule: bool = False


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh (Foxglove TriangleListPrimitive with indices).

    Attributes:
      name: entity id (within a body entity: the geom's name).
      T_world_mesh: (4, 4) pose of the mesh frame.
      vertices_m: (V, 3) vertices in the mesh frame, metres.
      faces: (F, 3) vertex indices of the triangles.
      color: (r, g, b[, a]).
    """

    name: str
    T_world_mesh: np.ndarray
    vertices_m: np.ndarray
    faces: np.ndarray
    color: tuple[float, ...] = (0.7, 0.2, 0.2, 1.0)


Primitive = Box | Cylinder | Mesh


def _geom_primitive(model, gid: int, T: np.ndarray, meshes: bool) -> Primitive | None:
    """One MuJoCo geom as a primitive at pose T (box, cylinder, capsule, sphere as a capsule of
    zero length and, if `meshes`, mesh); None for other types. Colour from its material if any."""
    import mujoco

    gt = mujoco.mjtGeom
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or f"geom{gid}"
    matid = int(model.geom_matid[gid])
    rgba = tuple(float(v) for v in (model.mat_rgba[matid] if matid >= 0
                                    else model.geom_rgba[gid]))
    size = np.asarray(model.geom_size[gid], np.float64)
    gtype = int(model.geom_type[gid])
    if gtype == gt.mjGEOM_BOX:
        return Box(name, T, tuple(size), rgba)
    if gtype in (gt.mjGEOM_CYLINDER, gt.mjGEOM_CAPSULE):
        return Cylinder(name, T, size[0], size[1], rgba, capsule=gtype == gt.mjGEOM_CAPSULE)
    if gtype == gt.mjGEOM_SPHERE:
        return Cylinder(name, T, size[0], 0.0, rgba, capsule=True)
    if meshes and gtype == gt.mjGEOM_MESH:
        mid = int(model.geom_dataid[gid])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        return Mesh(name, T, np.array(model.mesh_vert[v0:v0 + nv], np.float64),
                    np.array(model.mesh_face[f0:f0 + nf], np.int64), rgba)
    return None


def scene_primitives_from_mujoco(model, data, geom_ids: Iterable[int]) -> list[Box | Cylinder]:
    """Box/Cylinder primitives for MuJoCo geoms (e.g. Scene.env_geoms).

    Boxes, cylinders, capsules and spheres (a capsule of zero length) are converted at their
    current world pose (`data.geom_xpos/xmat`: run mujoco.mj_forward first); planes, meshes and
    other types are skipped. Colours come from the geom's material if it has one.

    Args:
      model, data: mujoco.MjModel and mujoco.MjData.
      geom_ids: geom ids to convert.

    Returns:
      Primitives named after the geoms (`geom<id>` for unnamed ones).
    """
    prims: list[Box | Cylinder] = []
    for gid in sorted(int(g) for g in geom_ids):
        T = np.eye(4)
        T[:3, :3] = np.asarray(data.geom_xmat[gid], np.float64).reshape(3, 3)
        T[:3, 3] = data.geom_xpos[gid]
        prim = _geom_primitive(model, gid, T, meshes=False)
        if prim is not None:
            prims.append(prim)
    return prims


def body_geometry_from_mujoco(model, body_frames: Mapping[int, str],
                              geom_groups: Sequence[int] = (0, 1, 2)) -> dict[str, list[Primitive]]:
    """The visible geoms of MuJoCo bodies as primitives in each body's own frame.

    For `EpisodeWriter.log_body_geometry`: each body becomes one entity attached to its frame,
    so it moves with the body's poses (`log_body_poses`, or /tf for the object). Boxes,
    cylinders, capsules, spheres and meshes are converted from `model.geom_pos/geom_quat` (the
    geom in its body's frame; the `T_world_*` field of each primitive then holds T_body_geom);
    other types are skipped. Only geoms in `geom_groups` are taken (0-2: what the renderer
    draws, so collision-only pieces of the object are left out).

    Args:
      model: mujoco.MjModel.
      body_frames: body id -> the frame name its entity is attached to.
      geom_groups: geom groups to include.

    Returns:
      frame name -> primitives (named after the geoms).
    """
    import mujoco

    out: dict[str, list[Primitive]] = {}
    for body, frame in body_frames.items():
        prims: list[Primitive] = []
        for gid in np.flatnonzero(np.asarray(model.geom_bodyid) == int(body)):
            gid = int(gid)
            if int(model.geom_group[gid]) not in geom_groups:
                continue
            T = np.eye(4)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, np.asarray(model.geom_quat[gid], np.float64))
            T[:3, :3], T[:3, 3] = R.reshape(3, 3), model.geom_pos[gid]
            prim = _geom_primitive(model, gid, T, meshes=True)
            if prim is not None:
                prims.append(prim)
        out[frame] = prims
    return out
