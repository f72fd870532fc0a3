"""Semantic keypoints of each object category, for the Dense Object Nets baseline.

A task's `keypoints` is one of these (tasks of one category share them). Each returns
(names, (P, 3) object-frame points, metres) from the instance's semantic frames:
  mug: rim points at -x (opposite the handle), +x, +y, -y; the handle's outermost point and its
    hole centre; the base centre.
  bowl: rim points at +-x, +-y; the inner floor centre; the base centre.
  bottle: the top centre, a neck point, body points at +-x, +-y (mid body), the base centre.
"""

from __future__ import annotations

import numpy as np

from ndfjax import shapes


def _rim_points(f: dict) -> dict:
    r = 0.5 * float(f["rim_radius"] + f["rim_inner_radius"])
    z = float(f["rim_center"][2])
    return {"rim_-x": [-r, 0, z], "rim_+x": [r, 0, z], "rim_+y": [0, r, z], "rim_-y": [0, -r, z]}


def _with_base(pts: dict) -> tuple[tuple[str, ...], np.ndarray]:
    pts["base"] = np.zeros(3)
    return tuple(pts), np.array([np.asarray(v, np.float64) for v in pts.values()])


def mug_keypoints(params: shapes.ShapeParams) -> tuple[tuple[str, ...], np.ndarray]:
    """Rim, handle and base keypoints of a mug (module docstring)."""
    f = shapes.semantic_frames(params)
    pts = _rim_points(f)
    pts["handle_outer"] = f["handle_grasp_point"]
    pts["handle_hole"] = f["T_obj_handle"][:3, 3]
    return _with_base(pts)


def bowl_keypoints(params: shapes.ShapeParams) -> tuple[tuple[str, ...], np.ndarray]:
    """Rim, floor and base keypoints of a bowl (module docstring)."""
    f = shapes.semantic_frames(params)
    pts = _rim_points(f)
    pts["floor"] = f["bottom_center"]
    return _with_base(pts)


def bottle_keypoints(params: shapes.ShapeParams) -> tuple[tuple[str, ...], np.ndarray]:
    """Top, neck, body and base keypoints of a bottle (module docstring)."""
    f = shapes.semantic_frames(params)
    rb, zb = float(f["body_radius"]), float(f["grasp_point_body"][2])
    return _with_base({
        "top": f["top_center"],
        "neck": [float(f["neck_radius"]), 0.0, float(f["grasp_point_neck"][2])],
        "body_+x": [rb, 0, zb], "body_-x": [-rb, 0, zb], "body_+y": [0, rb, zb],
        "body_-y": [0, -rb, zb]})
