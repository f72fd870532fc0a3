"""The NDF pick-and-place policy, pure JAX: demo targets, the batched grasp/place solve, inversion.

Method (as the reference Neural Descriptor Fields system, see docs/POLICY.md):

* Targets. Grasp: the mean over K demonstrations of the pose descriptor of the gripper query
  points at the demonstrated grasp, F(T_world_tcp_grasp_k | P_k), each demo encoded from its own
  cloud (so centred on its own cloud mean). Place: the fixture's (rack or shelf) query points at
  the fixture pose expressed relative to the object in its START pose,
  T_k = inv(T_place_rel_k) @ T_world_fixture_k, described with demo k's start latent, where
  T_place_rel_k is the object's motion from start to place
  (T_world_obj_place_k = T_place_rel_k @ T_world_obj_start_k). By the network's SE(3)
  equivariance this equals describing the fixture at T_world_fixture_k with the latent of the
  cloud moved by T_place_rel_k (tested in tests/test_policy.py).
* Solve (one trial; `jax.vmap` over trials is the batched GPU path). Encode the test cloud once;
  optimise the TCP pose against the grasp target and the fixture pose "as it would have to stand
  relative to the object where it is now", T_hat, against the place target, both with the
  multi-start optimiser of `pose_opt`, returning every start's final pose and energy.
* Place inversion. The object motion that brings the object to the fixture is
  T_rel = T_world_fixture @ inv(T_hat); the object's place pose is T_rel @ T_world_obj_now and,
  since the object moves rigidly with the hand, the TCP place pose is T_rel @ T_world_tcp_grasp.

Place query frame. The fixture's query points are given in the fixture frame, whose origin (e.g.
the rack's base on the table) can be far from the object. The optimiser draws initial
translations around the cloud centre and turns each start about its frame's origin, so the place
pose is optimised for a query frame p (`Targets.T_fixture_p`, a pure translation of the fixture
frame) and converted back: T_hat_fixture = T_hat_p @ inv(T_fixture_p). `PolicyConfig.place_frame`
picks p's origin: "object" (default), the mean over demos of where the object's cloud centre was
at placement, in the fixture frame, so that at the solution p's origin lies at the test cloud's
centre (up to shape variation), inside the initial translation box, and rotations turn the
fixture about the object; or "query", the centroid of the query points (for the rack, 15-16 cm
from the mug's centre: outside the +-5 cm box, and a small turn there moves the object far).

Grasp post-process (optional, `PolicyConfig.grasp_refine`, after the reference): the TCP is moved
along its closing axis (tcp y) onto the mean of the cloud points within `grasp_refine_radius_m`,
so the fingers straddle the local thin feature (a rim, a handle, a neck) symmetrically.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import fields, fused_energy, occnet, pose_opt, se3, validate
from ndfjax.fused_energy import EnergyConfig
from ndfjax.occnet import OccNetConfig
from ndfjax.pose_opt import PoseOptConfig

PRESETS = ("gpu", "cpu-bf16", "cpu", "cpu-fast", "reference")
AUTO = "auto"  # a command line's word for `auto_preset()`, resolved before any config is made
PLACE_FRAMES = ("object", "query")
# CPU flags (Linux /proc/cpuinfo names) of instructions that multiply bfloat16 natively; XLA's
# CPU matmuls in bf16 are fast only with them (BENCHMARKS.md: 4-5x float32 on a Xeon with both,
# half of float32 on an AMD EPYC with neither).
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_flags() -> frozenset[str]:
    """The host CPU's feature flags as Linux lists them (empty where /proc/cpuinfo is absent)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def auto_preset(backend: str | None = None,
                flags: frozenset[str] | None = None) -> tuple[str, str]:
    """(preset, why) for this machine: "gpu" on an accelerator; on a CPU "cpu-bf16" when it
    multiplies bf16 natively (`BF16_CPU_FLAGS`), else "cpu" (float32). The same machine always
    gets the same preset (no timing decides it); `scripts/cpu_matmul_rate.py` measures both
    precisions where the flags mislead.

    Args:
      backend: JAX's backend name (default `jax.default_backend()`).
      flags: CPU flags (default `cpu_flags()`).
    """
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu":
        return "gpu", f"JAX runs on {backend}"
    flags = cpu_flags() if flags is None else flags
    have = [f for f in BF16_CPU_FLAGS if f in flags]
    if have:
        return "cpu-bf16", f"this CPU multiplies bf16 natively ({', '.join(have)})"
    return "cpu", ("this CPU has no bf16 matmul instructions (" + " / ".join(BF16_CPU_FLAGS)
                   + "): float32 is faster")


def resolve_preset(name: str) -> tuple[str, str]:
    """(preset, why): `auto_preset()` for AUTO, else the name itself (checked against PRESETS)."""
    if name == AUTO:
        return auto_preset()
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {(AUTO, *PRESETS)}.")
    return name, "asked for"


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Settings of the policy (all static: they shape the jitted computation).

    Attributes:
      layers: descriptor layers, "all" (the reference's best), "first" or "last".
      metric: descriptor distance, "l1" (the reference's mean absolute error) or "l2".
      grasp_opt: optimiser settings of the grasp (TCP pose) search.
      place_opt: optimiser settings of the place (fixture pose) search.
      n_query_points: query points used per stage (the demo's points are subsampled evenly if it
        has more); 500 as in the reference.
      n_cloud_points: points of the observed cloud the environment should render (1500 during
        pose optimisation, as in the reference); the policy itself accepts any N >= k.
      grasp_refine: apply the grasp post-process (see the module docstring).
      grasp_refine_radius_m: radius of the cloud neighbourhood of the grasp point, metres.
      grasp_refine_min_points: fewer neighbours than this leave the grasp unchanged.
      solve_chunk: trials per jitted batched call in `solve_trials` (bounds memory). It is part
        of the computation: the same cloud and key give bitwise the same poses for the same
        solve_chunk, whatever the number of trials (the main job's single trial is padded to it),
        but not across chunk sizes (float rounding of batched vs unbatched kernels, amplified by
        the optimisation to centimetres).
      place_frame: origin of the place query frame, "object" or "query" (module docstring).
      query_scale: scale of both query-point sets about the centre of their bounding box (the
        paper's query-point-scale ablation: 0.1 to 10 times the box); 1 leaves them as given.
      n_demos: use the first n of the K demonstrations (the paper's number-of-demos ablation);
        0 uses all.
      energy: how the pose energies are computed (`fused_energy.EnergyConfig`: the reference
        `fields.pose_energy` by default; "fused" and bf16 are measured in BENCHMARKS.md).
    """

    layers: str = "all"
    metric: str = "l1"
    grasp_opt: PoseOptConfig = dataclasses.field(default_factory=PoseOptConfig)
    place_opt: PoseOptConfig = dataclasses.field(default_factory=PoseOptConfig)
    n_query_points: int = 500
    n_cloud_points: int = 1500
    grasp_refine: bool = False
    grasp_refine_radius_m: float = 0.02
    grasp_refine_min_points: int = 5
    solve_chunk: int = 16
    place_frame: str = "object"
    query_scale: float = 1.0
    n_demos: int = 0
    energy: EnergyConfig = dataclasses.field(default_factory=EnergyConfig)

    def __post_init__(self):
        if self.layers not in occnet.LAYER_CHOICES:
            raise ValueError(f"layers must be one of {occnet.LAYER_CHOICES}, got {self.layers!r}.")
        if self.metric not in fields.METRICS:
            raise ValueError(f"metric must be one of {fields.METRICS}, got {self.metric!r}.")
        if self.place_frame not in PLACE_FRAMES:
            raise ValueError(f"place_frame must be one of {PLACE_FRAMES}, got "
                             f"{self.place_frame!r}.")
        if self.n_query_points < 1 or self.n_cloud_points < 1 or self.solve_chunk < 1:
            raise ValueError("n_query_points, n_cloud_points and solve_chunk must be >= 1.")
        if self.grasp_refine_min_points < 0:
            raise ValueError(f"grasp_refine_min_points must be >= 0, got "
                             f"{self.grasp_refine_min_points}.")
        if not self.query_scale > 0 or self.n_demos < 0:
            raise ValueError(f"query_scale must be > 0 and n_demos >= 0 (0: all), got "
                             f"{self.query_scale} and {self.n_demos}.")
        if not self.grasp_refine_radius_m > 0:
            raise ValueError(
                f"grasp_refine_radius_m must be > 0, got {self.grasp_refine_radius_m}.")

    @classmethod
    def preset(cls, name: str, **overrides) -> PolicyConfig:
        """Named settings.

        "gpu": the evaluation's: grasp 128 starts, the best 16 after 25 iterations run on to 300;
          place 256 starts, the best 16 after 25 run on to 300; 300 query points; 1000 cloud
          points (as in training and in the demos); the grasp post-process on; 25 trials per
          jitted call. 0.24-0.29 s per trial in the batched solve on an H200 / H100
          (docs/POLICY.md).
        "cpu": for a 2-core CPU main job (under 5 min for three tasks), float32: grasp 32
          starts, the best 8 after 25 iterations run on to 150; place 64 starts, the best 8 run
          on to 200;
          150 query points; 1000 cloud points (the network was trained and the demos recorded
          with 1000: at 500 the k-NN encoder sees a sparser cloud and the expert grasp no longer
          has the lowest energy); the grasp post-process on (the optimum is centimetres off the
          rim along the closing axis without it). About 6-9x less descriptor work per stage
          than "reference"; measured in docs/POLICY.md. One trial per jitted call (solve_chunk 1):
          the main job solves a single trial, and an evaluation with the same preset then
          returns the same poses for the same cloud and key.
        "cpu-bf16": "cpu" (the same starts, iterations and query points) with the fused energy in
          bfloat16 matmuls with float32 accumulation (`fused_energy`, precision "bf16"): the
          main job's choice (`auto_preset`) on CPUs with bf16 instructions. On a 2-core Intel
          Xeon with AMX and AVX512-BF16 (XLA's bf16 matmuls about 5x faster than float32) 6.8-7.1
          s per task against 15.7-16.4 s; on 100 upright development-seed trials a task 247
          against 246 of 300 with the teleport check and 205 against 196 physically
          (BENCHMARKS.md). On CPUs without them bf16 is slower than float32: use "cpu".
        "cpu-fast": "cpu" with 100 query points, the pruned starts run on to 100 (grasp) and 150
          (place) iterations, and the fused energy in float32: 7.4-8.3 s per task against
          16.1-16.9 s, at some success (236 against 246 of 300 with the teleport check;
          BENCHMARKS.md). For CPUs without bf16 instructions.
        "reference": the original system's: 10 starts x 500 Adam iterations per stage, 500 query
          points, 1500 cloud points, no post-process.

        Args:
          name: one of PRESETS.
          **overrides: further PolicyConfig fields.
        """
        if name == "reference":
            base = cls(grasp_opt=PoseOptConfig(n_iters=500), place_opt=PoseOptConfig(n_iters=500),
                       n_query_points=500, n_cloud_points=1500)
        elif name == "gpu":
            base = cls(grasp_opt=PoseOptConfig(n_starts=128, n_iters=300, prune_to=16,
                                               prune_after=25),
                       place_opt=PoseOptConfig(n_starts=256, n_iters=300, prune_to=16,
                                               prune_after=25),
                       n_query_points=300, n_cloud_points=1000, grasp_refine=True,
                       solve_chunk=25)
        elif name in ("cpu", "cpu-bf16", "cpu-fast"):
            fast = name == "cpu-fast"
            energy = {"cpu": EnergyConfig(), "cpu-fast": EnergyConfig(impl="fused"),
                      "cpu-bf16": EnergyConfig(impl="fused", precision="bf16")}[name]
            base = cls(grasp_opt=PoseOptConfig(n_starts=32, n_iters=100 if fast else 150,
                                               prune_to=8, prune_after=25),
                       place_opt=PoseOptConfig(n_starts=64, n_iters=150 if fast else 200,
                                               prune_to=8, prune_after=25),
                       n_query_points=100 if fast else 150, n_cloud_points=1000,
                       grasp_refine=True, solve_chunk=1, energy=energy)
        else:
            raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}.")
        return dataclasses.replace(base, **overrides)

    def with_trajectory(self, on: bool = True) -> PolicyConfig:
        """The same settings, recording (or not) every start's energy at every iteration."""
        return dataclasses.replace(
            self, grasp_opt=dataclasses.replace(self.grasp_opt, record_trajectory=on),
            place_opt=dataclasses.replace(self.place_opt, record_trajectory=on))


class Targets(NamedTuple):
    """What the demonstrations teach (a pytree of arrays; pass it as a traced argument).

    Attributes:
      grasp_query_pts: (Q, 3) gripper query points in the TCP frame, metres.
      grasp_target: (Q, D) mean demo descriptor of the grasp.
      place_query_pts: (Qp, 3) fixture query points in the place query frame p, metres.
      place_target: (Qp, D) mean demo descriptor of the place.
      T_fixture_p: (4, 4) pose of the place query frame in the fixture frame (a translation to the
        centroid of the fixture query points).
      grasp_demo_pts: (Q, 3) demo 0's grasp query points relative to demo 0's cloud mean (world
        axes), for drawing the target next to a test cloud.
      place_demo_pts: (Qp, 3) demo 0's place query points (at T = inv(T_place_rel) @
        T_world_fixture) relative to its cloud mean.
    """

    grasp_query_pts: jax.Array
    grasp_target: jax.Array
    place_query_pts: jax.Array
    place_target: jax.Array
    T_fixture_p: jax.Array
    grasp_demo_pts: jax.Array
    place_demo_pts: jax.Array


class Solution(NamedTuple):
    """Every start's outcome of one trial's solve (leading axis B when batched).

    Attributes:
      T_world_tcp_grasp: (Mg, 4, 4) final TCP poses of the grasp starts (post-processed when
        `grasp_refine` is on).
      grasp_energy: (Mg,) their energies (before the post-process).
      T_world_fixture_hat: (Mp, 4, 4) final fixture poses relative to the object as it stands.
      T_rel: (Mp, 4, 4) the object motion of each place start, T_world_fixture @ inv(T_hat).
      place_energy: (Mp,) their energies.
      grasp_traj: (Mg, n_iters) energies over iterations, or None (record_trajectory off).
      place_traj: (Mp, n_iters) or None.
      center_world: (3,) the test cloud's mean, metres.
    """

    T_world_tcp_grasp: jax.Array
    grasp_energy: jax.Array
    T_world_fixture_hat: jax.Array
    T_rel: jax.Array
    place_energy: jax.Array
    grasp_traj: jax.Array | None
    place_traj: jax.Array | None
    center_world: jax.Array


# ---------------------------------------------------------------------------------------------
# Point clouds from files
# ---------------------------------------------------------------------------------------------


def load_point_cloud(path: str | os.PathLike, scale: float = 1.0) -> np.ndarray:
    """Loads a point cloud from .npy (N, >=3), .npz (first array or key "points") or .ply.

    Rows with NaN/inf are dropped (depth sensors write NaN for missing returns). Extra columns of
    a .npy array (colour, normals) are ignored. A .ply mesh gives its vertices. The result is
    checked by `ndfjax.validate.point_cloud` (metric extent: a cloud spanning more than 2 m is
    rejected as millimetres).

    Args:
      path: the file.
      scale: multiplies the coordinates (1e-3 for a file in millimetres).

    Returns:
      (N, 3) float32 points, metres.

    Raises:
      ValueError: unknown extension, unreadable or empty file, wrong shape, no finite point, or
        an implausible extent; the message names the file.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        raise ValueError(f"point cloud file {path!r} does not exist.")
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale!r}.")
    if ext in (".npy", ".npz"):
        try:
            if ext == ".npy":
                pts = np.load(path, allow_pickle=False)
            else:
                with np.load(path, allow_pickle=False) as z:
                    if not z.files:
                        raise ValueError("the archive holds no array")
                    key = "points" if "points" in z.files else z.files[0]
                    pts = z[key]
        except (EOFError, OSError, ValueError) as err:  # empty, truncated, pickled, not NumPy
            raise ValueError(f"could not read point cloud file {path!r} (empty or not a NumPy "
                             f"{ext} file?): {err}.") from err
    elif ext == ".ply":
        import trimesh  # host-side only

        try:
            geom = trimesh.load(path, process=False)
        except Exception as err:  # trimesh raises many types for bad files
            raise ValueError(f"could not read PLY file {path!r}: {err}.") from err
        if not hasattr(geom, "vertices"):
            raise ValueError(f"PLY file {path!r} holds no vertices (got {type(geom).__name__}).")
        pts = np.asarray(geom.vertices)
    else:
        raise ValueError(f"unsupported point cloud file {path!r}: use .npy (N, 3), .npz or .ply.")
    pts = np.asarray(pts)
    if pts.ndim == 3 and pts.shape[0] == 1:
        raise ValueError(f"point cloud in {path!r} has shape {pts.shape}, a batch of one cloud; "
                         "save it as (N, 3) (cloud[0]).")
    if pts.ndim != 2 or pts.shape[1] < 3:
        hint = " (2-D points? add a z column)" if pts.ndim == 2 and pts.shape[1] == 2 else ""
        raise ValueError(f"point cloud in {path!r} must have shape (N, 3) (or (N, >3) with xyz "
                         f"first), got {pts.shape}{hint}.")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"point cloud in {path!r} must hold numbers, got dtype {pts.dtype}.")
    pts = pts[:, :3].astype(np.float64) * scale
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] == 0:
        raise ValueError(f"point cloud in {path!r} has no finite point.")
    return validate.point_cloud(pts, where=f"point cloud {path!r}")


def subsample_points(points: np.ndarray, n: int, seed: int = 0,
                     replace: bool = False) -> np.ndarray:
    """n points of a cloud (N, 3): a seeded subset without replacement.

    Args:
      points: (N, 3).
      n: points wanted.
      seed: integer seed of the choice.
      replace: allow drawing with replacement, which a cloud with fewer than n points needs
        (copies add no shape information; the encoder sees fewer distinct neighbours).

    Returns:
      (n, 3) float32.

    Raises:
      ValueError: N < n without replace=True.
    """
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}.")
    if points.shape[0] < n and not replace:
        raise ValueError(f"the cloud has {points.shape[0]} points, fewer than the {n} wanted; "
                         "pass fewer (the policy accepts any N >= the encoder's k) or "
                         "replace=True to repeat points.")
    rng = np.random.default_rng(seed)
    idx = rng.choice(points.shape[0], size=n, replace=points.shape[0] < n)
    return points[idx]


def _even_subset(n_total: int, n: int) -> np.ndarray:
    """Indices of n evenly spaced entries of range(n_total) (all of them when n >= n_total)."""
    if n >= n_total:
        return np.arange(n_total)
    return np.round(np.linspace(0, n_total - 1, n)).astype(np.int64)


# ---------------------------------------------------------------------------------------------
# Targets
# ---------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("net_cfg", "layers"))
def _demo_descriptor(params, net_cfg: OccNetConfig, layers: str, cloud_world, T_world_q,
                     query_pts_q):
    latent = occnet.encode_unchecked(params, net_cfg, cloud_world)
    return fields.pose_descriptor(params, net_cfg, latent, T_world_q, query_pts_q, layers)


def _check_stack(name: str, T, k: int) -> np.ndarray:
    T = np.asarray(T, np.float32)
    if T.shape != (k, 4, 4):
        raise ValueError(f"{name} must have shape ({k}, 4, 4) (one per demo), got {T.shape}.")
    for i in range(k):
        validate.rigid_transform(T[i], where=f"demo {i} {name}")
    return T


def _host_mean(descriptors) -> jax.Array:
    """Mean over demos in float64 NumPy, then float32: XLA's CPU mean of large arrays depends on
    the thread count (1 vs 2 cores gave different targets, and the main job a grasp 4 cm away),
    NumPy's does not, so the targets are the same on every machine for the same descriptors."""
    stack = np.stack([np.asarray(d, np.float64) for d in descriptors])
    return jnp.asarray(stack.mean(axis=0).astype(np.float32))


def scale_about_box_centre(points: np.ndarray, scale: float) -> np.ndarray:
    """(Q, 3) points scaled by `scale` about the centre of their bounding box (unchanged, the
    same array, for scale 1)."""
    if scale == 1.0:
        return points
    c = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return (c + scale * (points - c)).astype(points.dtype)


def build_targets(
    params: dict,
    net_cfg: OccNetConfig,
    cfg: PolicyConfig,
    demo_clouds_world,
    T_world_tcp_grasp,
    query_pts_gripper,
    T_place_rel,
    T_world_fixture,
    query_pts_fixture,
) -> Targets:
    """Grasp and place targets from K demonstrations.

    Args:
      params: occnet parameters.
      net_cfg: network sizes.
      cfg: policy settings (layers, n_query_points).
      demo_clouds_world: K clouds, each (N_k, 3) world metres, of the object in its START pose
        (a list, or a (K, N, 3) array); the sizes may differ.
      T_world_tcp_grasp: (K, 4, 4) demonstrated TCP grasp poses.
      query_pts_gripper: (Q0, 3) gripper query points in the TCP frame (evenly subsampled to
        cfg.n_query_points).
      T_place_rel: (K, 4, 4) object motion start -> place of each demo.
      T_world_fixture: (K, 4, 4) fixture pose in each demo scene.
      query_pts_fixture: (Q0p, 3) fixture query points in the fixture frame (subsampled likewise).

    Returns:
      Targets.
    """
    clouds = list(demo_clouds_world)
    k = len(clouds)
    if k == 0:
        raise ValueError("no demonstrations given (K = 0); record demos first.")
    if cfg.n_demos:
        if cfg.n_demos > k:
            raise ValueError(f"PolicyConfig.n_demos={cfg.n_demos} but only {k} demonstrations "
                             "were given; record more or lower n_demos.")
        k = cfg.n_demos
        clouds = clouds[:k]
        T_world_tcp_grasp, T_place_rel, T_world_fixture = (
            np.asarray(T_world_tcp_grasp)[:k], np.asarray(T_place_rel)[:k],
            np.asarray(T_world_fixture)[:k])
    clouds = [validate.point_cloud(c, min_points=net_cfg.k, where=f"demo {i} cloud")
              for i, c in enumerate(clouds)]
    T_grasp = _check_stack("T_world_tcp_grasp", T_world_tcp_grasp, k)
    T_rel = _check_stack("T_place_rel", T_place_rel, k)
    T_fix = _check_stack("T_world_fixture", T_world_fixture, k)
    q_g = validate.query_points(query_pts_gripper, where="query_pts_gripper")
    q_f = validate.query_points(query_pts_fixture, where="query_pts_fixture")
    q_g = scale_about_box_centre(q_g[_even_subset(q_g.shape[0], cfg.n_query_points)],
                                 cfg.query_scale)
    q_f = scale_about_box_centre(q_f[_even_subset(q_f.shape[0], cfg.n_query_points)],
                                 cfg.query_scale)

    T_fixture_p = np.eye(4, dtype=np.float32)
    T_fixture_p[:3, 3] = place_frame_origin(cfg.place_frame, clouds, T_rel, T_fix, q_f)
    q_p = q_f - T_fixture_p[:3, 3]  # (Qp, 3) in the place query frame

    grasp_desc, place_desc, demo_pts = [], [], []
    for i in range(k):
        grasp_desc.append(_demo_descriptor(params, net_cfg, cfg.layers, clouds[i], T_grasp[i],
                                           q_g))
        T_world_p = np.linalg.inv(T_rel[i].astype(np.float64)) @ T_fix[i] @ T_fixture_p
        place_desc.append(_demo_descriptor(params, net_cfg, cfg.layers, clouds[i],
                                           T_world_p.astype(np.float32), q_p))
        if i == 0:
            c0 = clouds[0].astype(np.float64).mean(axis=0)
            demo_pts = [q_g @ T_grasp[0][:3, :3].T + T_grasp[0][:3, 3] - c0,
                        q_p @ T_world_p[:3, :3].T + T_world_p[:3, 3] - c0]
    return Targets(
        grasp_query_pts=jnp.asarray(q_g),
        grasp_target=_host_mean(grasp_desc),
        place_query_pts=jnp.asarray(q_p),
        place_target=_host_mean(place_desc),
        T_fixture_p=jnp.asarray(T_fixture_p),
        grasp_demo_pts=jnp.asarray(demo_pts[0], jnp.float32),
        place_demo_pts=jnp.asarray(demo_pts[1], jnp.float32),
    )


def place_frame_origin(kind: str, demo_clouds_world, T_place_rel, T_world_fixture,
                       query_pts_fixture) -> np.ndarray:
    """(3,) origin of the place query frame in the fixture frame (see the module docstring).

    Args:
      kind: "object" (mean over demos of the placed cloud centre) or "query" (query centroid).
      demo_clouds_world: K start clouds (N_k, 3).
      T_place_rel: (K, 4, 4) object motions start -> place.
      T_world_fixture: (K, 4, 4).
      query_pts_fixture: (Q, 3) fixture frame.
    """
    if kind == "query":
        return np.asarray(query_pts_fixture, np.float64).mean(axis=0)
    if kind != "object":
        raise ValueError(f"place frame must be one of {PLACE_FRAMES}, got {kind!r}.")
    origins = []
    for c, T_rel, T_fix in zip(demo_clouds_world, T_place_rel, T_world_fixture, strict=True):
        placed = np.asarray(T_rel, np.float64) @ np.append(np.asarray(c, np.float64).mean(0), 1)
        origins.append((np.linalg.inv(np.asarray(T_fix, np.float64)) @ placed)[:3])
    return np.mean(origins, axis=0)


# ---------------------------------------------------------------------------------------------
# Place inversion
# ---------------------------------------------------------------------------------------------


def object_motion(T_world_fixture: jax.Array, T_world_fixture_hat: jax.Array) -> jax.Array:
    """The object motion that brings the real fixture into the optimised relative pose.

    Args:
      T_world_fixture: (4, 4) where the fixture really is.
      T_world_fixture_hat: (4, 4) where it would have to be relative to the object as it stands.

    Returns:
      (4, 4) T_rel = T_world_fixture @ inv(T_hat): moving the object by T_rel (left-multiplied)
      restores the optimised object-fixture relation.
    """
    return T_world_fixture @ se3.inv_T(T_world_fixture_hat)


def place_poses(T_rel: jax.Array, T_world_obj_now: jax.Array, T_world_tcp_grasp: jax.Array):
    """Object and TCP poses at the place, for an object moved rigidly with the hand.

    Args:
      T_rel: (4, 4) object motion (`object_motion`).
      T_world_obj_now: (4, 4) the object's current pose.
      T_world_tcp_grasp: (4, 4) the grasp pose of the TCP.

    Returns:
      (T_world_obj_place (4, 4), T_world_tcp_place (4, 4)).
    """
    return T_rel @ T_world_obj_now, T_rel @ T_world_tcp_grasp


# ---------------------------------------------------------------------------------------------
# The solve
# ---------------------------------------------------------------------------------------------


def refine_grasp(T_world_tcp: jax.Array, cloud_world: jax.Array, radius_m: float,
                 min_points: int) -> jax.Array:
    """Moves the TCP along its closing axis (y) onto the mean of the nearby cloud points.

    Args:
      T_world_tcp: (4, 4) grasp pose.
      cloud_world: (N, 3) observed cloud, metres.
      radius_m: neighbourhood radius around the TCP position, metres.
      min_points: fewer neighbours leave the pose unchanged.

    Returns:
      (4, 4) the post-processed pose (same rotation).
    """
    p = T_world_tcp[:3, 3]
    near = (jnp.sum((cloud_world - p) ** 2, axis=-1) < radius_m**2).astype(cloud_world.dtype)
    n = jnp.sum(near)
    mean = jnp.sum(near[:, None] * cloud_world, axis=0) / jnp.maximum(n, 1.0)
    y = T_world_tcp[:3, 1]
    shift = jnp.dot(mean - p, y) * y
    p_new = jnp.where(n >= min_points, p + shift, p)
    return T_world_tcp.at[:3, 3].set(p_new)


def solve(params: dict, net_cfg: OccNetConfig, cfg: PolicyConfig, targets: Targets,
          cloud_world: jax.Array, T_world_fixture: jax.Array, key: jax.Array) -> Solution:
    """One trial: encode the cloud, optimise grasp and place from every start (traceable).

    `jax.vmap` it over (cloud_world, key) for many trials (see `solve_batch`).

    Args:
      params: occnet parameters.
      net_cfg: network sizes (static).
      cfg: policy settings (static).
      targets: from `build_targets`.
      cloud_world: (N, 3) observed object cloud, world metres.
      T_world_fixture: (4, 4) fixture pose in the test scene.
      key: PRNG key of the starts.

    Returns:
      Solution.
    """
    key_grasp, key_place = jax.random.split(key)
    latent = occnet.encode_unchecked(params, net_cfg, cloud_world)

    def grasp_energy(T_world_tcp):
        return fused_energy.pose_energy(params, net_cfg, latent, T_world_tcp,
                                        targets.grasp_query_pts, targets.grasp_target,
                                        cfg.metric, cfg.layers, cfg.energy)

    def place_energy(T_world_p):
        return fused_energy.pose_energy(params, net_cfg, latent, T_world_p,
                                        targets.place_query_pts, targets.place_target,
                                        cfg.metric, cfg.layers, cfg.energy)

    grasp = pose_opt.optimize_poses(grasp_energy, key_grasp, latent.center_world, cfg.grasp_opt)
    place = pose_opt.optimize_poses(place_energy, key_place, latent.center_world, cfg.place_opt)

    T_grasp = grasp.T_all  # (Mg, 4, 4)
    if cfg.grasp_refine:
        T_grasp = jax.vmap(refine_grasp, in_axes=(0, None, None, None))(
            T_grasp, cloud_world, cfg.grasp_refine_radius_m, cfg.grasp_refine_min_points)
    T_hat = place.T_all @ se3.inv_T(targets.T_fixture_p)  # (Mp, 4, 4) fixture frame
    T_rel = jax.vmap(object_motion, in_axes=(None, 0))(T_world_fixture, T_hat)
    return Solution(
        T_world_tcp_grasp=T_grasp,
        grasp_energy=grasp.energy_all,
        T_world_fixture_hat=T_hat,
        T_rel=T_rel,
        place_energy=place.energy_all,
        grasp_traj=grasp.energy_traj,
        place_traj=place.energy_traj,
        center_world=latent.center_world,
    )


_solve_jit = jax.jit(solve, static_argnames=("net_cfg", "cfg"))


def check_solve_inputs(net_cfg: OccNetConfig, cloud_world, T_world_fixture,
                       where: str = "cloud") -> np.ndarray:
    """Checks one trial's cloud ((N, 3) metres, >= k distinct points) and fixture pose.

    Returns:
      The cloud as float32 (N, 3).

    Raises:
      ValueError: as `ndfjax.validate.point_cloud` and `ndfjax.validate.rigid_transform`.
    """
    validate.rigid_transform(T_world_fixture, where="T_world_fixture",
                             max_translation_m=validate.MAX_TRANSLATION_M)
    return validate.point_cloud(cloud_world, min_points=net_cfg.k, where=where)


def solve_jit(params: dict, net_cfg: OccNetConfig, cfg: PolicyConfig, targets: Targets,
              cloud_world, T_world_fixture, key: jax.Array) -> Solution:
    """`solve` jitted for one trial, after `check_solve_inputs`.

    The main job and the evaluation go through `solve_trials` (`solve_trial` for one trial):
    with cfg.solve_chunk 1 it runs this same program, with larger chunks a vmapped one that
    rounds differently (other poses). Prefer `solve_trial`.
    """
    cloud = check_solve_inputs(net_cfg, cloud_world, T_world_fixture)
    return _solve_jit(params, net_cfg, cfg, targets, jnp.asarray(cloud),
                      jnp.asarray(T_world_fixture, jnp.float32), key)


@functools.partial(jax.jit, static_argnames=("net_cfg", "cfg"))
def solve_batch(params: dict, net_cfg: OccNetConfig, cfg: PolicyConfig, targets: Targets,
                clouds_world: jax.Array, T_world_fixture: jax.Array,
                keys: jax.Array) -> Solution:
    """`solve` vmapped over trials: clouds (B, N, 3), keys (B,) -> Solution with leading B."""
    return jax.vmap(solve, in_axes=(None, None, None, None, 0, None, 0))(
        params, net_cfg, cfg, targets, clouds_world, T_world_fixture, keys)


def trial_key(seed: int, trial_index: int) -> jax.Array:
    """The PRNG key of one trial's solve: independent of batching and of worker counts."""
    return jax.random.fold_in(jax.random.key(seed), trial_index)


def trial_keys(seed: int, trial_indices) -> jax.Array:
    """(B,) keys `trial_key(seed, i)` of the given trial indices."""
    idx = jnp.asarray(np.asarray(trial_indices, np.uint32))
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(idx)


def solve_trials(params: dict, net_cfg: OccNetConfig, cfg: PolicyConfig, targets: Targets,
                 clouds_world, T_world_fixture, keys, progress=None) -> Solution:
    """Solves B trials in jitted chunks of cfg.solve_chunk (the last one padded), on the host.

    Every chunk has the same shape, so there is one compilation whatever B is, and each trial's
    result depends only on its own cloud and key (and the config, solve_chunk included). With
    solve_chunk 1 each trial runs the unbatched jitted `solve` (the main job's program).

    Args:
      params, net_cfg, cfg, targets: as in `solve`.
      clouds_world: (B, N, 3) observed clouds.
      T_world_fixture: (4, 4) fixture pose (the same for all trials).
      keys: (B,) PRNG keys (e.g. `trial_key(seed, i)`).
      progress: optional callable(n_done) called after each chunk.

    Returns:
      Solution of NumPy arrays with leading axis B.
    """
    clouds = np.asarray(clouds_world)
    if clouds.ndim != 3 or clouds.shape[2] != 3 or clouds.shape[0] == 0:
        raise ValueError(f"clouds_world must have shape (B, N, 3) with B >= 1 (B trials), got "
                         f"{clouds.shape}; for one (N, 3) cloud call solve_trial.")
    clouds = np.stack([check_solve_inputs(net_cfg, cl, T_world_fixture, where=f"trial {i} cloud")
                       for i, cl in enumerate(clouds)])
    if np.shape(keys)[:1] != (clouds.shape[0],):
        raise ValueError(f"keys must hold one PRNG key per trial ({clouds.shape[0]}), got shape "
                         f"{np.shape(keys)}.")
    b, c = clouds.shape[0], cfg.solve_chunk
    T_fix = jnp.asarray(T_world_fixture, jnp.float32)
    outs = []
    for start in range(0, b, c):
        idx = np.minimum(np.arange(start, start + c), b - 1)  # pad with the last trial
        if c == 1:
            # One trial per call: the unbatched program (the main job's). XLA compiles a vmap
            # over one trial to a different program whose rounding differs: with the shipped
            # network, the "cpu" preset and the seed-0 mug cloud, its best grasp energy was
            # 0.000849 against 0.000921 and other poses.
            sol = _solve_jit(params, net_cfg, cfg, targets, jnp.asarray(clouds[start]), T_fix,
                             keys[start])
            sol = jax.tree_util.tree_map(lambda x: x[None], sol)
        else:
            sol = solve_batch(params, net_cfg, cfg, targets, jnp.asarray(clouds[idx]), T_fix,
                              keys[idx])
        n_real = min(c, b - start)
        outs.append(jax.tree_util.tree_map(lambda x, n=n_real: np.asarray(x)[:n], sol))
        if progress is not None:
            progress(start + n_real)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *outs)


def solve_trial(params: dict, net_cfg: OccNetConfig, cfg: PolicyConfig, targets: Targets,
                cloud_world, T_world_fixture, key: jax.Array) -> Solution:
    """One trial through `solve_trials` (padded to cfg.solve_chunk): the main job's solve.

    The evaluation solves its trials with `solve_trials` too, so for the same cloud, key and
    config this returns bitwise the poses and energies the evaluation gets for that trial
    (tests/test_policy.py).

    Args:
      params, net_cfg, cfg, targets: as in `solve`.
      cloud_world: (N, 3) observed cloud, world metres.
      T_world_fixture: (4, 4) fixture pose.
      key: the trial's PRNG key (e.g. `trial_key(seed, i)`).

    Returns:
      Solution of NumPy arrays for the one trial (no leading axis).
    """
    cloud = check_solve_inputs(net_cfg, cloud_world, T_world_fixture)
    return solution_of_trial(solve_trials(params, net_cfg, cfg, targets, cloud[None],
                                          T_world_fixture, key[None]), 0)


def solution_of_trial(sol: Solution, i: int) -> Solution:
    """Trial i of a batched (NumPy) Solution."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[i], sol)
