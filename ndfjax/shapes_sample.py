"""The v1 family's random draws behind `shapes.sample_params`.

Parameter distributions of `sample_params` (U[a, b] uniform; every length in metres, angles in
degrees; a draw that violates a constraint is redrawn from the same generator, so the result is
still a deterministic function of the seed):

  mug
    height H                      U[0.07, 0.13]
    outer radius at the bottom    U[0.035, 0.048]
    top radius - bottom radius    U[-0.004, 0.010]   (taper; negative: narrower at the top)
    bulge (round body)            U[0, 0.005] added as bulge * sin(pi * z / H)
    wall thickness t              U[0.003, 0.006]    (normal to the wall)
    bottom thickness              U[0.004, 0.008]
    bottom chamfer                U[0.001, 0.003]
    handle chord length           U[0.040, min(0.085, H - 0.026)] between the two attachment points
    handle chord centre height    U[0.013 + L/2, H - 0.013 - L/2]
    handle protrusion             U[0.034, 0.046]    centreline distance from the chord
    handle arc half-angle         U[85, 105]
    handle cross-section          in-plane half-thickness U[0.0035, 0.0055], width half-axis
                                  U[0.004, 0.008]
    Derived: the handle ends sit at the wall mid-surface (the chord between them follows the wall's
    taper), the arc is scaled along the chord by handle_scale = (L / 2) / (R sin(half-angle)),
    which must lie in [0.5, 2] (observed 0.63-1.49 over 200 seeds); the in-plane half-thickness is
    divided by sqrt(handle_scale) before scaling. A draw is rejected unless the handle ends sink
    into the wall (cap points inside the wall solid), no handle point enters the cavity, the
    handle stays 2 mm below the rim and above the table, and the hole's centre is at least
    1 cm + 1.5 mm from every surface (a 1 cm peg passes along +y with 1.5 mm clearance).
  bowl
    outer rim radius R            U[0.05, 0.10]      (10-20 cm across)
    height                        R * U[0.35, 0.70]
    flat bottom radius            R * U[0.30, 0.55]
    rim angle (profile slope)     U[60, 90]          (90: vertical at the rim; smaller: flared)
    wall thickness                U[0.003, 0.006]
    foot ring (probability 0.5)   height U[0.004, 0.008], outer radius bottom radius *
                                  U[0.85, 1.0], ring width U[0.003, 0.006]
    The outer profile is an elliptical arc from the flat bottom (tangent horizontal) to the rim
    (tangent at the rim angle); the inner surface is its inward normal offset by the wall.
  bottle (a closed solid)
    height H                      U[0.15, 0.30]
    body radius                   U[0.030, 0.045]    (bottom radius = body radius * U[0.95, 1])
    body height                   H * U[0.45, 0.62]
    neck radius                   U[0.011, 0.018]
    neck height                   H * U[0.12, 0.25]
    lip radius - neck radius      U[0.001, 0.003], lip height U[0.004, 0.008]
    shoulder exponent k           U[1.0, 2.5]        (1: conical, larger: rounder shoulder)
    bottom chamfer                U[0.002, 0.006]
    shoulder height = H - body - neck - lip, at least 0.01 (redrawn otherwise).
    Body diameters are 6-9 cm (a Panda hand opens 8 cm); the neck and lip (diameter <= 4.2 cm)
    are always graspable.
"""

from __future__ import annotations

import numpy as np

from ndfjax.shapes import (
    ShapeParams,
    bottle_params,
    bowl_params,
    mug_params,
)


def _draw_mug(rng: np.random.Generator) -> ShapeParams:
    U = rng.uniform
    h = U(0.07, 0.13)
    rb = U(0.035, 0.048)
    rt = rb + U(-0.004, 0.010)
    chord = U(0.040, max(0.0401, min(0.085, h - 0.026)))
    zc = U(0.013 + chord / 2, max(0.0131 + chord / 2, h - 0.013 - chord / 2))
    return mug_params(
        height=h,
        radius_bottom=rb,
        radius_top=rt,
        bulge=U(0.0, 0.005),
        wall=U(0.003, 0.006),
        bottom=U(0.004, 0.008),
        chamfer=U(0.001, 0.003),
        handle_chord=chord,
        handle_center_z=zc,
        handle_protrusion=U(0.034, 0.046),
        handle_half_angle_deg=U(85, 105),
        handle_thickness=U(0.0035, 0.0055),
        handle_width=U(0.004, 0.008),
    )


def _draw_bowl(rng: np.random.Generator) -> ShapeParams:
    U = rng.uniform
    r = U(0.05, 0.10)
    foot = rng.uniform() < 0.5
    rb = r * U(0.30, 0.55)
    kw = {}
    if foot:
        kw = dict(
            foot_height=U(0.004, 0.008),
            foot_radius=rb * U(0.85, 1.0),
            foot_width=U(0.003, 0.006),
        )
    return bowl_params(
        radius=r,
        height=r * U(0.35, 0.70),
        bottom_radius=rb,
        rim_angle_deg=U(60, 90),
        wall=U(0.003, 0.006),
        **kw,
    )


def _draw_bottle(rng: np.random.Generator) -> ShapeParams:
    U = rng.uniform
    h = U(0.15, 0.30)
    rbody = U(0.030, 0.045)
    rn = U(0.011, 0.018)
    lip_h = U(0.004, 0.008)
    return bottle_params(
        height=h,
        body_radius=rbody,
        bottom_radius=rbody * U(0.95, 1.0),
        body_height=h * U(0.45, 0.62),
        neck_radius=rn,
        neck_height=h * U(0.12, 0.25),
        lip_radius=rn + U(0.001, 0.003),
        lip_height=lip_h,
        shoulder_exponent=U(1.0, 2.5),
        chamfer=U(0.002, 0.006),
    )


DRAWS = {"mug": _draw_mug, "bowl": _draw_bowl, "bottle": _draw_bottle}  # category -> draw


def draw(category: str, rng: np.random.Generator) -> ShapeParams:
    """One draw of `category` from the distributions above (ValueError if it violates a
    constraint; `shapes.sample_params` then redraws from the same generator).

    Raises:
      ValueError: a category without a distribution here (also when a draw is invalid).
    """
    if category not in DRAWS:
        raise ValueError(f"no v1 distribution for category {category!r}; known: {tuple(DRAWS)}")
    return DRAWS[category](rng)
