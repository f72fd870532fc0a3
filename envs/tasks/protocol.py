"""What a task is: the `Task` and `Fixture` values that every task module fills in.

A task (hang a mug on the rack, stand a bowl on the shelf, ...) is one frozen `Task` value,
defined in its own module of this package (`envs/tasks/<name>.py`, module attribute `TASK`) and
found by name through the registry (`envs.tasks.get`). Code outside the task modules reads the
task's attributes and calls its functions; it never asks which task it is. A fixture (the rack,
the shelf) is a `Fixture` value (envs/tasks/fixtures.py) that several tasks may share.

What each part is used for:
  * scene (envs/scene.py): `Fixture.build` adds the fixture to the MjSpec, `density_kg_m3` gives
    the object's mass;
  * success checks (envs/tasks/checks.py): `Fixture.geoms`, `Fixture.reference_height_m`,
    `min_height_margin_m`, `upright_required`;
  * the scripted expert (envs/demonstrator.py): `expert_plans`, `view` (render_rgb);
  * the policy (envs/policy_env.py): `preplace_offset_world`, `Fixture.query_geoms` and
    `Fixture.query_box` (its query points);
  * the approach search of the simulated place check (envs/approach_search.py):
    `approach_variants` (`Task.variants`);
  * the evaluation (envs/evaluation.py): `category` (test instances), `start_spin_in_arbitrary`;
  * the DON baseline (envs/don_policy.py): `keypoints`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class Fixture:
    """A fixture of the scene that objects are placed on.

    Attributes:
      name: the fixture's body name in the scene; its geoms are named "<name>_*".
      build: build(spec, scene_cfg) adds the fixture's body and geoms to a mujoco.MjSpec.
      reference_height_m: reference_height_m(scene_cfg) -> the world height (m) that the place
        checks' minimum centre-of-mass height is measured from (rack: the peg's height at the
        pole; shelf: the plate top).
      query_geoms: names of the geoms whose joint bounding box (world axes) bounds the policy's
        fixture query points (`envs.policy_env.fixture_query_points`).
      query_box: query_box(lo, hi, scene_cfg) -> (lo, hi): that box (world, m, (3,) each)
        adjusted to where the placed object's functional part goes.
      position_world: position_world(scene_cfg) -> (3,) where scene_cfg puts the fixture (world,
        m; the rack: its base centre on the table, the shelf: its plate top's centre).
    """

    name: str
    build: Callable[[Any, Any], None]
    reference_height_m: Callable[[Any], float]
    query_geoms: tuple[str, ...]
    query_box: Callable[[np.ndarray, np.ndarray, Any], tuple[np.ndarray, np.ndarray]]
    position_world: Callable[[Any], Any]

    def geoms(self, scene) -> frozenset[int]:
        """Geom ids of this fixture in a built envs.scene.Scene (empty when it is absent)."""
        from envs import scene as scene_lib

        return scene_lib.geoms_with_prefix(scene.model, f"{self.name}_")


@dataclasses.dataclass(frozen=True)
class CameraView:
    """A free camera aimed at the fixture (envs.demonstrator.render_rgb).

    Attributes:
      lookat_above_fixture_m: the look-at point's height above the fixture frame's origin, m.
      azimuth_deg, elevation_deg, distance_m: mujoco.MjvCamera's free-camera parameters.
    """

    lookat_above_fixture_m: float
    azimuth_deg: float
    elevation_deg: float = -20.0
    distance_m: float = 0.9


class ApproachVariant(NamedTuple):
    """One way of doing a place's last straight move and release (envs/approach_search.py).

    Attributes:
      name: short name for the records ("nominal" for the task's own approach).
      preplace_offset_world: (3,) pre-place pose minus place pose, world metres: the straight
        place line comes from there.
      release_shift_world: (3,) where the object is released relative to the planned place pose,
        world metres (the whole place pose, hand and object, moved by it).
    """

    name: str
    preplace_offset_world: np.ndarray
    release_shift_world: np.ndarray


@dataclasses.dataclass(frozen=True)
class Task:
    """One task: which objects go where, how the expert does it and how success is judged.

    Attributes:
      name: registry name (also the demo folder demos/<name> and the results' file names).
      category: ndfjax.shapes category of its objects.
      fixture: where the object goes.
      upright_required: both place checks (teleport and physical) require an upright object
        (z axis within checks.UPRIGHT_MAX_TILT_DEG of world z).
      min_height_margin_m: the placed object's centre of mass must stay above
        `fixture.reference_height_m` minus this margin.
      density_kg_m3: density of the object's material (mass and inertia from its mesh).
      expert_plans: expert_plans(params, T_world_obj_start, scene_cfg, com_obj) -> the scripted
        expert's candidates (envs.tasks.grasps.Plan) in order of preference; [] when no grasp
        fits the instance. com_obj: (3,) centre of mass in the object frame, or None.
      preplace_offset_world: preplace_offset_world(scene_cfg) -> (3,) world offset (m) of the
        pre-place pose from the place pose: the straight last move of the place comes from there.
      view: the camera of envs.demonstrator.render_rgb.
      start_spin_in_arbitrary: the evaluation's "arbitrary" start turns the object about its own
        axis by U[-pi/3, pi/3] before tilting it (objects that are not revolved: the mug's handle).
      keypoints: keypoints(params) -> (names, (P, 3) object-frame points) of the DON baseline.
      approach_variants: approach_variants(scene_cfg) -> tuple of ApproachVariant, the first the
        nominal one (`preplace_offset_world`, no release shift): the approaches and releases that
        the simulated approach search tries (None: the nominal one only; `variants`).
      place_retries: names of approach variants (pre-place offsets only, no release shift) to
        come in again from, in order, when the place line is blocked (`retry_approaches`,
        envs.motions.place); () for none.
    """

    name: str
    category: str
    fixture: Fixture
    upright_required: bool
    min_height_margin_m: float
    density_kg_m3: float
    expert_plans: Callable[..., list]
    preplace_offset_world: Callable[[Any], np.ndarray]
    view: CameraView
    start_spin_in_arbitrary: bool
    keypoints: Callable[[Any], tuple[tuple[str, ...], np.ndarray]]
    approach_variants: Callable[[Any], tuple[ApproachVariant, ...]] | None = None
    place_retries: tuple[str, ...] = ()

    def variants(self, scene_cfg) -> tuple[ApproachVariant, ...]:
        """The approach variants of a scene: `approach_variants`, or only the nominal one.

        Raises:
          ValueError: the task's first variant is not its nominal approach.
        """
        nominal = ApproachVariant("nominal", np.asarray(self.preplace_offset_world(scene_cfg),
                                                        np.float64), np.zeros(3))
        if self.approach_variants is None:
            return (nominal,)
        out = tuple(self.approach_variants(scene_cfg))
        if (not out or not np.allclose(out[0].preplace_offset_world, nominal.preplace_offset_world)
                or np.any(out[0].release_shift_world)):
            raise ValueError(f"task {self.name!r}: approach_variants must start with the nominal "
                             "approach (preplace_offset_world, no release shift); fix its module "
                             "in envs/tasks/")
        return out

    def retry_approaches(self, scene_cfg) -> tuple[tuple[str, np.ndarray], ...]:
        """(name, (3,) pre-place offset) of each of `place_retries`, in order (the `retries` of
        envs.motions.place).

        Raises:
          ValueError: a name is not one of the task's variants, or names one with a release
            shift (a retry changes only where the line comes from).
        """
        by_name = {v.name: v for v in self.variants(scene_cfg)}
        out = []
        for name in self.place_retries:
            v = by_name.get(name)
            if v is None:
                raise ValueError(f"task {self.name!r}: place retry {name!r} is not one of its "
                                 f"approach variants {sorted(by_name)}; fix its module in "
                                 "envs/tasks/")
            if np.any(v.release_shift_world):
                raise ValueError(f"task {self.name!r}: place retry {name!r} moves the release; "
                                 "retries may change only the pre-place offset")
            out.append((name, np.asarray(v.preplace_offset_world, np.float64)))
        return tuple(out)
