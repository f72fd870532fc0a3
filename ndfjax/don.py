"""Dense Object Nets (Florence, Manuelli & Tedrake, 2018): the 2D baseline of the NDF paper.

A fully convolutional network maps an image of the scene to a D-dimensional descriptor per pixel
(D = 16 by default, as in the DON work). It is trained self-supervised: two views of the same
object (other camera, other object pose) whose pixel correspondences follow from known geometry
(depth, camera poses, object poses, an occlusion check) feed the pixelwise contrastive loss.

* Network (`DonConfig`, `init`, `descriptors`): a small ResNet-style U-Net in NHWC. A 3x3 stem,
  `n_stages` stride-2 stages (width doubling, one residual block each), then as many
  nearest-neighbour upsampling stages that concatenate the encoder's skip features, a residual
  block each, and a 1x1 head to D channels at the input resolution. Residual blocks normalise
  over channels per pixel (a layer norm, no batch statistics, so the network is a pure function
  of one image). Input: RGB in [-0.5, 0.5], optionally a depth channel (`use_depth`).
* Geometry (`lift_pixel`, `project_point`, `correspondence`): the pinhole conventions of
  `ndfjax.cameras` (MuJoCo camera frame, looks along -z, pixel centres at +0.5, z-depth), for
  one pixel, in jnp so that pairs are sampled on the device inside the training step.
* Loss (`contrastive_loss`): matches pulled together (mean squared descriptor distance);
  non-matches pushed beyond `margin` with a squared hinge, divided by the number of non-matches
  that are inside the margin ("hard-negative scaling", as in the DON paper) rather than by all,
  for object-object and object-background non-matches separately.
* Registration (`kabsch`): the least-squares rigid transform between two point sets (SVD),
  NumPy float64, used by the keypoint policy (envs/don_policy.py).
* Training (`DonTrainConfig`, `train`): an optimiser (`ndfjax.optim.Optimizer`, Adam by default)
  on batches of view pairs drawn from a `Bank` of rendered views (envs/don_data.py renders it),
  one jitted step; checkpoints with the checksummed atomic I/O of ndfjax.checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ndfjax import checkpoint, optim, shapes, train_log
from ndfjax import train as train_lib
from ndfjax.train_loss import global_norm

PyTree = Any
_STATE_FILE = checkpoint.STATE_FILE


# ----------------------------------------------------------------------------------------------
# Network
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DonConfig:
    """Sizes of the descriptor network.

    Attributes:
      descriptor_dim: D, channels of the output (16, as in the DON work).
      width: channels after the stem; stage s has width * 2**(s+1).
      n_stages: stride-2 stages; image sides must be divisible by 2**n_stages.
      use_depth: a fourth input channel with the depth image.
    """

    descriptor_dim: int = 16
    width: int = 32
    n_stages: int = 3
    use_depth: bool = False

    def __post_init__(self):
        if min(self.descriptor_dim, self.width, self.n_stages) < 1:
            raise ValueError(f"DonConfig sizes must be >= 1, got {self}")

    @classmethod
    def tiny(cls) -> DonConfig:
        """A small network for fast unit tests."""
        return cls(descriptor_dim=4, width=4, n_stages=2)

    @property
    def in_channels(self) -> int:
        return 4 if self.use_depth else 3


def _conv_init(draw, k: int, c_in: int, c_out: int) -> dict:
    std = math.sqrt(2.0 / (k * k * c_in))  # He initialisation for ReLU
    return {"W": std * draw((k, k, c_in, c_out)), "b": jnp.zeros((c_out,), jnp.float32)}


def _conv(p: dict, x: jax.Array, stride: int = 1) -> jax.Array:
    """x: (N, H, W, C_in) -> (N, H/stride, W/stride, C_out), 'SAME' padding."""
    y = jax.lax.conv_general_dilated(x, p["W"], (stride, stride), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + p["b"]


def _norm_init(c: int) -> dict:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


def _norm(p: dict, x: jax.Array) -> jax.Array:
    mu = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.var(x, axis=-1, keepdims=True)
    return (x - mu) * jax.lax.rsqrt(var + 1e-5) * p["scale"] + p["bias"]


def _block_init(draw, c: int) -> dict:
    return {"norm_0": _norm_init(c), "conv_0": _conv_init(draw, 3, c, c),
            "norm_1": _norm_init(c), "conv_1": _conv_init(draw, 3, c, c)}


def _block(p: dict, x: jax.Array) -> jax.Array:
    y = _conv(p["conv_0"], jax.nn.relu(_norm(p["norm_0"], x)))
    y = _conv(p["conv_1"], jax.nn.relu(_norm(p["norm_1"], y)))
    return x + y


def _n_weights(cfg: DonConfig) -> int:
    widths = [cfg.width * 2 ** s for s in range(cfg.n_stages + 1)]
    n = 9 * cfg.in_channels * cfg.width + cfg.width * cfg.descriptor_dim
    for s in range(cfg.n_stages):
        n += 9 * widths[s] * widths[s + 1] + 2 * 9 * widths[s + 1] ** 2
        n += 9 * (widths[s + 1] + widths[s]) * widths[s] + 2 * 9 * widths[s] ** 2
    return n


def init(key: jax.Array, cfg: DonConfig) -> dict:
    """Initialises the parameters: {"stem", "down_s", "up_s", "head"} of float32 arrays.

    All weights come from ONE standard-normal draw, cut into the layers in order: one random
    op instead of one per layer (each distinct shape would otherwise compile its own sampler).
    """
    flat = jax.random.normal(key, (_n_weights(cfg),), jnp.float32)
    offset = [0]

    def draw(shape):
        n = int(np.prod(shape))
        out = flat[offset[0]:offset[0] + n].reshape(shape)
        offset[0] += n
        return out

    params: dict = {"stem": _conv_init(draw, 3, cfg.in_channels, cfg.width)}
    widths = [cfg.width * 2 ** s for s in range(cfg.n_stages + 1)]
    for s in range(cfg.n_stages):
        params[f"down_{s}"] = {"conv": _conv_init(draw, 3, widths[s], widths[s + 1]),
                               "block": _block_init(draw, widths[s + 1])}
    for s in reversed(range(cfg.n_stages)):
        params[f"up_{s}"] = {"conv": _conv_init(draw, 3, widths[s + 1] + widths[s], widths[s]),
                             "block": _block_init(draw, widths[s])}
    params["head"] = _conv_init(draw, 1, cfg.width, cfg.descriptor_dim)
    if offset[0] != flat.shape[0]:
        raise RuntimeError("ndfjax.don: _n_weights is out of step with the layers of init")
    return params


def param_count(params: PyTree) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params)))


def network_input(rgb: jax.Array, depth_m: jax.Array, cfg: DonConfig) -> jax.Array:
    """The network's input image from a colour and a depth image.

    Args:
      rgb: (H, W, 3) uint8.
      depth_m: (H, W) metric z-depth (used only with cfg.use_depth).

    Returns:
      (H, W, cfg.in_channels) float32: RGB in [-0.5, 0.5], depth as (d - 1 m) / 0.5 m, clipped.
    """
    x = rgb.astype(jnp.float32) / 255.0 - 0.5
    if cfg.use_depth:
        d = jnp.clip((depth_m.astype(jnp.float32) - 1.0) / 0.5, -3.0, 3.0)
        x = jnp.concatenate([x, d[..., None]], axis=-1)
    return x


def descriptors(params: dict, cfg: DonConfig, image: jax.Array) -> jax.Array:
    """Dense descriptors of one image.

    Args:
      params: from `init`.
      cfg: the network's sizes.
      image: (H, W, cfg.in_channels) from `network_input`; H and W divisible by 2**n_stages.

    Returns:
      (H, W, cfg.descriptor_dim) float32 descriptors (not normalised, as in DON).
    """
    h, w, c = image.shape
    f = 2 ** cfg.n_stages
    if h % f or w % f:
        raise ValueError(f"image {h}x{w} must have sides divisible by 2**n_stages = {f}; "
                         "choose another downscale or n_stages")
    if c != cfg.in_channels:
        raise ValueError(f"image has {c} channels, the network takes {cfg.in_channels} "
                         f"(use_depth={cfg.use_depth})")
    x = jax.nn.relu(_conv(params["stem"], image[None]))
    skips = []
    for s in range(cfg.n_stages):
        skips.append(x)
        x = jax.nn.relu(_conv(params[f"down_{s}"]["conv"], x, stride=2))
        x = _block(params[f"down_{s}"]["block"], x)
    for s in reversed(range(cfg.n_stages)):
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest-neighbour upsampling
        x = jax.nn.relu(_conv(params[f"up_{s}"]["conv"], jnp.concatenate([x, skips[s]], -1)))
        x = _block(params[f"up_{s}"]["block"], x)
    return _conv(params["head"], x)[0]


# ----------------------------------------------------------------------------------------------
# Pixel geometry and correspondences
# ----------------------------------------------------------------------------------------------


class ViewGeom(NamedTuple):
    """What a view's geometry needs (one view; leading axes when batched).

    Attributes:
      depth_m: (H, W) metric z-depth; pixels that see nothing hold the far plane.
      mask: (H, W) bool, the object's pixels.
      T_world_cam: (4, 4) camera pose (MuJoCo convention, looks along -z).
      T_world_obj: (4, 4) object pose when the view was rendered.
    """

    depth_m: jax.Array
    mask: jax.Array
    T_world_cam: jax.Array
    T_world_obj: jax.Array


def lift_pixel(uv: jax.Array, depth_m: jax.Array, T_world_cam: jax.Array,
               focal_px: float, width: int, height: int) -> jax.Array:
    """World point (3,) seen at pixel uv (2,) (column, row; integer = pixel centre) with
    z-depth depth_m (), as `ndfjax.cameras.depth_to_points_world`."""
    x = (uv[0] + 0.5 - 0.5 * width) / focal_px
    y = -(uv[1] + 0.5 - 0.5 * height) / focal_px
    p_cam = depth_m * jnp.stack([x, y, -jnp.ones_like(x)])
    return T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]


def project_point(p_world: jax.Array, T_world_cam: jax.Array, focal_px: float, width: int,
                  height: int) -> tuple[jax.Array, jax.Array]:
    """(uv (2,) continuous pixel coordinates, z-depth ()) of a world point, as
    `ndfjax.cameras.project_world`; z-depth <= 0 is behind the camera."""
    p_cam = T_world_cam[:3, :3].T @ (p_world - T_world_cam[:3, 3])
    z = -p_cam[2]
    z_safe = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)  # no division by zero; flagged by z <= 0
    u = focal_px * p_cam[0] / z_safe + 0.5 * width - 0.5
    v = -focal_px * p_cam[1] / z_safe + 0.5 * height - 0.5
    return jnp.stack([u, v]), z


def correspondence(uv_a: jax.Array, view_a: ViewGeom, view_b: ViewGeom, focal_px: float,
                   depth_tol_m: float = 0.005) -> tuple[jax.Array, jax.Array]:
    """The pixel of view B that sees the object point seen at pixel uv_a of view A.

    The point is lifted with A's depth, carried into the object frame (A's object pose) and out
    with B's object pose, then projected into B. It is a match only if uv_a is an object pixel
    of A, the projection lands inside B on an object pixel, and B's depth there agrees with the
    projected depth to depth_tol_m (otherwise something else is in front: occluded).

    Args:
      uv_a: (2,) int32 pixel (column, row) of A.
      view_a, view_b: the two views (same image size).
      focal_px: focal length in pixels of both cameras.
      depth_tol_m: occlusion tolerance, metres.

    Returns:
      (uv_b (2,) int32, rounded, clipped into the image; valid () bool).
    """
    height, width = view_a.depth_m.shape
    col, row = uv_a[0], uv_a[1]
    p_world_a = lift_pixel(uv_a.astype(jnp.float32), view_a.depth_m[row, col], view_a.T_world_cam,
                           focal_px, width, height)
    T_b_a = view_b.T_world_obj @ jnp.linalg.inv(view_a.T_world_obj)  # world(A) -> world(B)
    p_world_b = T_b_a[:3, :3] @ p_world_a + T_b_a[:3, 3]
    uv, z = project_point(p_world_b, view_b.T_world_cam, focal_px, width, height)
    uv_b = jnp.round(uv).astype(jnp.int32)
    inside = (uv_b[0] >= 0) & (uv_b[0] < width) & (uv_b[1] >= 0) & (uv_b[1] < height) & (z > 0)
    uv_b = jnp.clip(uv_b, 0, jnp.array([width - 1, height - 1]))
    seen = jnp.abs(view_b.depth_m[uv_b[1], uv_b[0]] - z) < depth_tol_m
    valid = view_a.mask[row, col] & inside & view_b.mask[uv_b[1], uv_b[0]] & seen
    return uv_b, valid


def _sample_pixels(key: jax.Array, mask: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """n pixels (n, 2) int32 (column, row) uniform over mask (H, W), and whether mask has any.

    Inverse-CDF sampling (cumulative count, searchsorted): O(H W + n log(H W)) memory and time,
    where `jax.random.categorical` would draw n x H x W Gumbel variables.
    """
    h, w = mask.shape
    cum = jnp.cumsum(mask.reshape(-1).astype(jnp.int32))  # (H W,)
    total = cum[-1]
    r = jax.random.randint(key, (n,), 0, jnp.maximum(total, 1))
    idx = jnp.searchsorted(cum, r, side="right")  # first pixel whose count exceeds r
    idx = jnp.minimum(idx, h * w - 1)
    return jnp.stack([idx % w, idx // w], axis=-1).astype(jnp.int32), total > 0


class PairSamples(NamedTuple):
    """Pixel pairs of one view pair (int32 (column, row) pixels, bool validity).

    Attributes:
      match_a, match_b, match_ok: (N, 2), (N, 2), (N,) corresponding pixels.
      nonmatch_a, nonmatch_b, nonmatch_ok: (N, 2), (N, 2), (N,) object pixel of A and another
        object pixel of B at least `min_nonmatch_px` from its match.
      background_a, background_b, background_ok: (N, 2), (N, 2), (N,) object pixel of A and a
        pixel of B off the object.
    """

    match_a: jax.Array
    match_b: jax.Array
    match_ok: jax.Array
    nonmatch_a: jax.Array
    nonmatch_b: jax.Array
    nonmatch_ok: jax.Array
    background_a: jax.Array
    background_b: jax.Array
    background_ok: jax.Array


def sample_pair(key: jax.Array, view_a: ViewGeom, view_b: ViewGeom, focal_px: float, n: int,
                min_nonmatch_px: float = 5.0, depth_tol_m: float = 0.005) -> PairSamples:
    """Matches, object non-matches and background non-matches of one view pair."""
    key_a, key_n, key_bg = jax.random.split(key, 3)
    uv_a, any_a = _sample_pixels(key_a, view_a.mask, n)
    uv_b, ok = jax.vmap(lambda uv: correspondence(uv, view_a, view_b, focal_px, depth_tol_m))(uv_a)
    ok = ok & any_a
    uv_n, any_b = _sample_pixels(key_n, view_b.mask, n)
    far = jnp.sum(jnp.square((uv_n - uv_b).astype(jnp.float32)), -1) > min_nonmatch_px ** 2
    uv_bg, any_bg = _sample_pixels(key_bg, ~view_b.mask, n)
    return PairSamples(uv_a, uv_b, ok, uv_a, uv_n, ok & any_b & far, uv_a, uv_bg,
                       jnp.full((n,), any_a & any_bg))


# ----------------------------------------------------------------------------------------------
# Loss
# ----------------------------------------------------------------------------------------------


def _safe_norm(x: jax.Array) -> jax.Array:
    sq = jnp.sum(x * x, axis=-1)
    # Double where: the gradient of sqrt at 0 is infinite, so keep 0 out of sqrt's argument.
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _at(desc: jax.Array, uv: jax.Array) -> jax.Array:
    return desc[uv[:, 1], uv[:, 0]]  # (N, D)


def contrastive_loss(desc_a: jax.Array, desc_b: jax.Array, s: PairSamples, margin: float,
                     background_weight: float = 1.0) -> tuple[jax.Array, dict]:
    """The pixelwise contrastive loss of one view pair.

    match = mean over valid matches of |d_a - d_b|^2; each non-match term = sum of
    max(0, margin - |d_a - d_b|)^2 over valid non-matches, divided by the number of them with a
    positive hinge (hard-negative scaling; at least 1).

    Args:
      desc_a, desc_b: (H, W, D) descriptors of the two views.
      s: the pixel pairs.
      margin: the non-match margin, descriptor units.
      background_weight: weight of the background non-match term.

    Returns:
      (loss (), metrics {"match", "nonmatch", "background", "n_match", "hard_fraction"}).
    """
    def hinge_term(uv_a, uv_b, ok):
        dist = _safe_norm(_at(desc_a, uv_a) - _at(desc_b, uv_b))
        h = jnp.square(jax.nn.relu(margin - dist)) * ok
        n_hard = jnp.sum((h > 0) & ok)
        return jnp.sum(h) / jnp.maximum(n_hard, 1), n_hard / jnp.maximum(jnp.sum(ok), 1)

    sq = jnp.sum(jnp.square(_at(desc_a, s.match_a) - _at(desc_b, s.match_b)), -1)
    n_match = jnp.sum(s.match_ok)
    match = jnp.sum(sq * s.match_ok) / jnp.maximum(n_match, 1)
    nonmatch, hard = hinge_term(s.nonmatch_a, s.nonmatch_b, s.nonmatch_ok)
    background, _ = hinge_term(s.background_a, s.background_b, s.background_ok)
    loss = match + nonmatch + background_weight * background
    return loss, {"match": match, "nonmatch": nonmatch, "background": background,
                  "n_match": n_match.astype(jnp.float32), "hard_fraction": hard}


# ----------------------------------------------------------------------------------------------
# Registration
# ----------------------------------------------------------------------------------------------


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
           ) -> tuple[np.ndarray, float]:
    """The rigid transform T (4, 4) minimising sum w_i |T src_i - dst_i|^2 (SVD, no reflection).

    Args:
      src, dst: (N, 3) corresponding points, N >= 3 not all collinear for a unique rotation.
      weights: (N,) non-negative, or None (all 1).

    Returns:
      (T_dst_src (4, 4) float64, weighted RMS residual in the points' units).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"kabsch needs two (N, 3) arrays with N >= 3, got {src.shape} and "
                         f"{dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(src),) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("kabsch weights must be (N,), non-negative, not all zero")
    w = w / w.sum()
    c_src, c_dst = w @ src, w @ dst
    H = (src - c_src).T @ ((dst - c_dst) * w[:, None])  # (3, 3) weighted cross-covariance
    U, _, Vt = np.linalg.svd(H)
    sign = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, sign]) @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c_dst - R @ c_src
    res = src @ R.T + T[:3, 3] - dst
    return T, float(np.sqrt(w @ np.sum(res * res, axis=1)))


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


class Bank(NamedTuple):
    """Rendered views of training instances, grouped by instance (pairs come from one instance).

    Attributes:
      rgb: (I, V, H, W, 3) uint8 colour images.
      depth_m: (I, V, H, W) float32 z-depth.
      mask: (I, V, H, W) bool object pixels.
      T_world_cam: (I, V, 4, 4) camera poses.
      T_world_obj: (I, V, 4, 4) object poses.
      focal_px: () focal length in pixels (every camera's).
    """

    rgb: jax.Array
    depth_m: jax.Array
    mask: jax.Array
    T_world_cam: jax.Array
    T_world_obj: jax.Array
    focal_px: jax.Array


@dataclasses.dataclass(frozen=True)
class DonTrainConfig:
    """A DON training run (one category). Defaults are for one GPU.

    Attributes:
      category: the shapes category whose training-split instances are rendered.
      net: the network's sizes.
      downscale: image downscale of the 640x480 scene cameras (1: full size; an object fills
        only ~1% of the image, ~2800 pixels at 640x480, ~700 at 320x240).
      n_instances: training instances rendered into the bank.
      n_poses: random object poses per instance (each seen by the 4 scene cameras).
      instance_start: offset into the training split (`shapes.split_seeds("train", ...)`).
      batch_size: view pairs per step.
      n_samples: matches (and non-matches of each kind) sampled per pair.
      margin: non-match margin (0.5, as the DON work's default).
      background_weight: weight of the background non-match term.
      min_nonmatch_px: object non-matches lie at least this far from the match, pixels.
      depth_tol_m: occlusion check tolerance, metres.
      lr: Adam learning rate (1e-4, as the DON work); grad_clip_norm: clip at this global norm.
      steps: the run's target step count; log_every, ckpt_every, eval_every: in steps (the
        evaluation, `correspondence_error`, runs on a held-out bank when `train` is given one).
      n_val_instances: training-split instances after the bank's, rendered for that evaluation.
      seed: PRNG seed of initialisation and pair sampling (the bank has its own seeds).
    """

    category: str = "mug"
    net: DonConfig = dataclasses.field(default_factory=DonConfig)
    downscale: int = 1
    n_instances: int = 100
    n_poses: int = 6
    instance_start: int = 0
    batch_size: int = 8
    n_samples: int = 1024
    margin: float = 0.5
    background_weight: float = 1.0
    min_nonmatch_px: float = 5.0
    depth_tol_m: float = 0.005
    lr: float = 1e-4
    grad_clip_norm: float = 1.0
    steps: int = 20_000
    log_every: int = 50
    ckpt_every: int = 1000
    eval_every: int = 1000
    n_val_instances: int = 8
    seed: int = 0

    def __post_init__(self):
        if self.category not in shapes.CATEGORIES:
            raise ValueError(f"DonTrainConfig.category={self.category!r}; choose one of "
                             f"{shapes.CATEGORIES}")
        for name in ("downscale", "n_instances", "n_poses", "batch_size", "n_samples", "steps",
                     "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"DonTrainConfig.{name} must be >= 1, got "
                                 f"{getattr(self, name)}")

    @staticmethod
    def tiny(**overrides) -> DonTrainConfig:
        """A few-second CPU configuration (tiny network, 80x60 images, 2 instances)."""
        kw = dict(net=DonConfig.tiny(), downscale=8, n_instances=2, n_poses=2, batch_size=2,
                  n_samples=64, steps=3, log_every=1, ckpt_every=2, eval_every=2,
                  n_val_instances=1)
        kw.update(overrides)
        return DonTrainConfig(**kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: Mapping) -> DonTrainConfig:
        return checkpoint.dataclass_from_dict(DonTrainConfig, d)


def default_optimizer(cfg: DonTrainConfig) -> optim.Optimizer:
    """Adam at cfg.lr (constant), with the PyTorch/optax default constants."""
    return optim.adam(cfg.lr)


def init_state(cfg: DonTrainConfig, optimizer: optim.Optimizer | None = None
               ) -> train_lib.TrainState:
    """Fresh parameters, optimiser state (None: `default_optimizer(cfg)`) and PRNG key from
    cfg.seed."""
    optimizer = optimizer or default_optimizer(cfg)
    key_init, key_run = jax.random.split(jax.random.key(cfg.seed))
    params = init(key_init, cfg.net)
    return train_lib.TrainState(params=params, opt_state=optimizer.init(params),
                                step=jnp.zeros((), jnp.int32), key=jax.random.key_data(key_run))


def _sample_batch(cfg: DonTrainConfig, bank: Bank, key: jax.Array):
    """(images (B, 2, H, W, C), PairSamples with leading B, masks of the B views (B, H, W)):
    random view pairs, each of one random instance."""

    def one(k):
        key_i, key_v, key_s = jax.random.split(k, 3)
        inst = jax.random.randint(key_i, (), 0, bank.rgb.shape[0])
        va, vb = jax.random.choice(key_v, bank.rgb.shape[1], (2,), replace=False)

        def view(v):
            return ViewGeom(bank.depth_m[inst, v], bank.mask[inst, v],
                            bank.T_world_cam[inst, v], bank.T_world_obj[inst, v])

        samples = sample_pair(key_s, view(va), view(vb), bank.focal_px, cfg.n_samples,
                              cfg.min_nonmatch_px, cfg.depth_tol_m)
        images = jnp.stack([network_input(bank.rgb[inst, v], bank.depth_m[inst, v], cfg.net)
                            for v in (va, vb)])
        return images, samples, bank.mask[inst, vb]

    return jax.vmap(one)(jax.random.split(key, cfg.batch_size))


def correspondence_error(params, cfg: DonTrainConfig, bank: Bank, key: jax.Array,
                         n_pairs: int = 16, n_samples: int = 128) -> dict:
    """How well descriptors find correspondences (the DON work's evaluation): for true matches
    of random view pairs, the pixel distance between the match and the object pixel of B whose
    descriptor is nearest to A's.

    Returns:
      {"median_px", "within_5px" (fraction), "n"}: over the valid matches of n_pairs pairs.
    """
    cfg_eval = dataclasses.replace(cfg, batch_size=n_pairs, n_samples=n_samples)
    images, s, mask_b = _sample_batch(cfg_eval, bank, key)
    b, _, h, w, c = images.shape
    desc = jax.vmap(lambda im: descriptors(params, cfg.net, im))(images.reshape(-1, h, w, c))
    desc = desc.reshape(b, 2, h * w, -1)

    def one(d, s_i, mask_b):
        q = _at(d[0].reshape(h, w, -1), s_i.match_a)  # (N, D)
        dist = jnp.sum(jnp.square(q[:, None] - d[1][None]), -1)  # (N, H W)
        best = jnp.argmin(jnp.where(mask_b.reshape(-1)[None], dist, jnp.inf), axis=1)
        pred = jnp.stack([best % w, best // w], -1)
        return jnp.linalg.norm((pred - s_i.match_b).astype(jnp.float32), axis=-1)

    err = jax.vmap(one)(desc, s, mask_b)
    ok = s.match_ok
    return {"median_px": jnp.nanmedian(jnp.where(ok, err, jnp.nan)),
            "within_5px": jnp.sum((err < 5.0) & ok) / jnp.maximum(jnp.sum(ok), 1),
            "n": jnp.sum(ok)}


def train_step(state: train_lib.TrainState, bank: Bank, cfg: DonTrainConfig,
               optimizer: optim.Optimizer | None = None) -> tuple[train_lib.TrainState, dict]:
    """One optimiser step (None: `default_optimizer(cfg)`) on cfg.batch_size pairs drawn from
    fold_in(state.key, state.step)."""
    optimizer = optimizer or default_optimizer(cfg)
    key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)
    images, samples, _ = _sample_batch(cfg, bank, key)
    b, _, h, w, c = images.shape

    def batch_loss(params):
        # One batched forward pass over all 2B images (no network inside the per-pair vmap).
        desc = jax.vmap(lambda im: descriptors(params, cfg.net, im))(images.reshape(-1, h, w, c))
        desc = desc.reshape(b, 2, h, w, -1)
        loss, metrics = jax.vmap(lambda d, s: contrastive_loss(
            d[0], d[1], s, cfg.margin, cfg.background_weight))(desc, samples)
        return jnp.mean(loss), jax.tree_util.tree_map(jnp.mean, metrics)

    (loss, metrics), grads = jax.value_and_grad(batch_loss, has_aux=True)(state.params)
    gnorm = global_norm(grads)
    scale = jnp.minimum(1.0, cfg.grad_clip_norm / jnp.maximum(gnorm, 1e-12))
    grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
    updates, opt_state = optimizer.update(grads, state.opt_state)
    params = optim.apply_updates(state.params, updates)
    metrics = {**metrics, "loss": loss, "grad_norm": gnorm}
    return state._replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


@functools.lru_cache(maxsize=4)
def _jitted_step(cfg: DonTrainConfig, optimizer: optim.Optimizer | None):
    """The jitted train_step of a config and optimiser (cached: a resumed run in the same
    process, as in the tests, does not compile again)."""
    return jax.jit(functools.partial(train_step, cfg=cfg, optimizer=optimizer))


def save_checkpoint(ckpt_dir: str | os.PathLike, state: train_lib.TrainState,
                    cfg: DonTrainConfig) -> Path:
    """Writes state and cfg to ckpt_dir atomically (`checkpoint.write_checkpoint`, state.json
    last; the optimiser state by its pytree paths)."""
    key = np.asarray(state.key)
    record = {"kind": "don", "key": [int(v) for v in key.reshape(-1)],
              "key_shape": list(key.shape), "config": cfg.to_dict(), "saved_unix_s": time.time()}
    trees = {"params": state.params, "opt_state": state.opt_state}
    return checkpoint.write_checkpoint(ckpt_dir, int(np.asarray(state.step)), trees, record)


EXPORT_DTYPES = ("float32", "float16")


def export_weights(ckpt_dir: str | os.PathLike, out_dir: str | os.PathLike,
                   dtype: str = "float16") -> Path:
    """Writes the params of a training checkpoint as an inference-only checkpoint in out_dir
    (state.json + params npz, no optimiser state), stored as `dtype`: "float16" halves the size
    of the shipped weights (11.6 -> 5.8 MB at the default size); they are computed in float32
    after loading. Returns the path of state.json.

    Raises:
      ValueError: no checkpoint at ckpt_dir, or an unknown dtype.
    """
    if dtype not in EXPORT_DTYPES:
        raise ValueError(f"dtype must be one of {EXPORT_DTYPES}, got {dtype!r}")
    state, cfg = load_checkpoint(ckpt_dir, params_only=True)
    params = jax.tree_util.tree_map(lambda a: np.asarray(a).astype(dtype), state.params)
    key = np.asarray(state.key)
    record = {"kind": "don", "key": [int(v) for v in key.reshape(-1)],
              "key_shape": list(key.shape), "config": cfg.to_dict(), "params_dtype": dtype,
              "exported_from": str(ckpt_dir), "saved_unix_s": time.time()}
    return checkpoint.write_checkpoint(out_dir, int(np.asarray(state.step)), {"params": params},
                                       record)


def load_checkpoint(ckpt_dir: str | os.PathLike, params_only: bool = False,
                    optimizer: optim.Optimizer | None = None
                    ) -> tuple[train_lib.TrainState, DonTrainConfig]:
    """Reads a checkpoint of `save_checkpoint` (or of its format 1), verifying checksums and
    structure.

    Args:
      ckpt_dir: the folder holding state.json.
      params_only: skip the optimiser state (opt_state is None), for inference.
      optimizer: the optimiser whose state was saved (None: `default_optimizer` of the stored
        config); its `init` gives the structure the stored state must have.

    Raises:
      ValueError: naming the file, when it is missing, corrupt, not a DON checkpoint or of
        another network config.
    """
    ckpt_dir = Path(ckpt_dir)
    path = ckpt_dir / _STATE_FILE
    if not path.is_file():
        raise ValueError(f"no DON checkpoint at {ckpt_dir}: {path} is missing; train one with "
                         "python -m experiments.train_don --category CAT --out RUN")
    record = checkpoint.read_record(ckpt_dir, required=("key", "key_shape", "config"))
    if record.get("kind") != "don":
        raise ValueError(f"{path} is not a DON checkpoint (kind {record.get('kind')!r})")
    try:
        cfg = DonTrainConfig.from_dict(record["config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path} is corrupt or not a DON checkpoint: {e}") from e
    template = jax.eval_shape(lambda: init(jax.random.key(0), cfg.net))
    stored = record.get("params_dtype", "float32")
    if stored not in EXPORT_DTYPES:
        raise ValueError(f"{path}: params_dtype {stored!r} is not one of {EXPORT_DTYPES}")
    opt_state = None
    if not params_only:
        if not {"opt_state", "opt_mu"} & set(record["files"]):  # format 2 / format 1
            raise ValueError(f"{ckpt_dir} holds exported weights (no optimiser state): it can "
                             "be evaluated, not resumed; resume from the training run's ckpt/")
        optimizer = optimizer or default_optimizer(cfg)
        opt_state = checkpoint.read_opt_state(ckpt_dir, record,
                                              jax.eval_shape(optimizer.init, template))
    stored_template = jax.tree_util.tree_map(
        lambda t: jax.ShapeDtypeStruct(t.shape, np.dtype(stored)), template)
    params = checkpoint.read_tree(ckpt_dir, record, "params", stored_template)
    params = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), params)
    state = train_lib.TrainState(
        params=params,
        opt_state=opt_state,
        step=np.asarray(record["step"], np.int32),
        key=np.asarray(record["key"], np.uint32).reshape(record["key_shape"]))
    return state, cfg


def train(cfg: DonTrainConfig, bank: Bank, out_dir: str | os.PathLike,
          opts: train_lib.RunOptions | None = None, val_bank: Bank | None = None,
          optimizer: optim.Optimizer | None = None) -> tuple[train_lib.TrainState, list[dict]]:
    """Trains (or resumes, with opts.resume) in out_dir: ckpt/, train_log.jsonl.

    The step count target is cfg.steps; opts.max_steps and opts.time_budget_s stop earlier with
    a checkpoint (the budget leaves room for it). Pairs are a pure function of the seed and the
    step, so a resumed run draws the pairs the uninterrupted run would have.

    With `val_bank` (views of other instances), `correspondence_error` on it is logged every
    cfg.eval_every steps and at the end (fixed pairs: the same key every time).

    `optimizer` (None: `default_optimizer(cfg)`) must be the same when resuming.

    Returns:
      (the final state, the log records written by this invocation).
    """
    opts = opts or train_lib.RunOptions()
    t_start = time.monotonic()
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "ckpt"
    if opts.resume and (ckpt_dir / _STATE_FILE).is_file():
        state, ckpt_cfg = load_checkpoint(ckpt_dir, optimizer=optimizer)
        if dataclasses.replace(ckpt_cfg, steps=cfg.steps) != cfg:
            raise ValueError(f"{ckpt_dir} was trained with another config; resume it with the "
                             "same flags (only --steps may change) or use another --out")
    else:
        state = init_state(cfg, optimizer)
    state = jax.tree_util.tree_map(jnp.asarray, state)
    bank = jax.tree_util.tree_map(jnp.asarray, bank)  # on the device once, not every step
    step_fn = _jitted_step(cfg, optimizer)
    eval_fn = None
    if val_bank is not None:
        val_bank = jax.tree_util.tree_map(jnp.asarray, val_bank)
        eval_fn = jax.jit(lambda p: correspondence_error(p, cfg, val_bank, jax.random.key(1)))

    t_eval = [0.0]  # measured, to stop before the time budget

    def evaluate(log):
        if eval_fn is None:
            return
        t0 = time.monotonic()
        rec = {"step": step, "eval": {k: float(v) for k, v in eval_fn(state.params).items()}}
        rec["eval_s"] = t_eval[0] = time.monotonic() - t0
        log.write(rec)
        records.append(rec)
    step = int(state.step)
    end = cfg.steps if opts.max_steps is None else min(cfg.steps, step + opts.max_steps)
    records: list[dict] = []
    t_step = t_ckpt = 0.0
    from tqdm.auto import tqdm

    pbar = tqdm(total=end, initial=step, desc="train don", disable=not opts.progress)
    with pbar, train_log.JsonlLog(out_dir / "train_log.jsonl") as log:
        log.write({"event": "start", "step": step, "end": end, "config": cfg.to_dict(),
                   "params": param_count(state.params)})
        while step < end:
            left = math.inf if opts.time_budget_s is None else (
                opts.time_budget_s - (time.monotonic() - t_start))
            if left < 2 * t_step + 2 * t_ckpt + 2 * t_eval[0] + 5.0:
                log.write({"event": "time_budget_stop", "step": step})
                break
            t0 = time.monotonic()
            state, metrics = step_fn(state, bank)
            step += 1
            pbar.update(1)
            if step % cfg.log_every == 0 or step == end or step == 1:
                rec = {"step": step, **{k: float(v) for k, v in metrics.items()},
                       "wall_s": time.monotonic() - t_start}
                log.write(rec)
                records.append(rec)
                pbar.set_postfix(loss=f"{rec['loss']:.4f}", match=f"{rec['match']:.4f}")
                t_step = max(t_step, time.monotonic() - t0) if step == 1 else (
                    time.monotonic() - t0)
            if cfg.eval_every and step % cfg.eval_every == 0 and step < end:
                evaluate(log)
            if cfg.ckpt_every and step % cfg.ckpt_every == 0 and step < end:
                t0 = time.monotonic()
                save_checkpoint(ckpt_dir, state, cfg)
                t_ckpt = time.monotonic() - t0
        if opts.eval_at_end:
            evaluate(log)
        save_checkpoint(ckpt_dir, state, cfg)
        log.write({"event": "stop", "step": step, "wall_s": time.monotonic() - t_start})
    return state, records
