"""Multi-start pose optimisation of an energy over SE(3), with any `ndfjax.optim.Optimizer`.

The optimiser knows nothing about networks: it minimises any JAX-traceable `energy_fn(T) -> ()`
over rigid transforms T (4, 4), from many random starts at once (`jax.vmap` over starts, a
`jax.lax.scan` over iterations). The caller jits the whole solve, closing over its arrays:

    import jax
    from ndfjax import fields, pose_opt

    cfg_opt = pose_opt.PoseOptConfig(n_starts=10, n_iters=500)

    @jax.jit
    def solve(params, latent, query_pts_q, target, key):
        def energy_fn(T_world_q):
            return fields.pose_energy(params, cfg_net, latent, T_world_q, query_pts_q, target,
                                      metric="l1")
        return pose_opt.optimize_poses(energy_fn, key, latent.center_world, cfg_opt)

    result = solve(params, latent, query_pts_q, target, jax.random.key(0))
    T_world_q = result.best_T

(`cfg_net` and `cfg_opt` are static: they are closed over, not passed as traced arguments.)

Parametrisation. Each start m has a fixed base rotation R0_m drawn uniformly on SO(3) and
optimises a tangent increment omega_m (3,) and a translation t_m (3,):

    T_m = [exp_so3(omega_m) @ R0_m | t_m]        ("left": increment in the world frame)
    T_m = [R0_m @ exp_so3(omega_m) | t_m]        ("right": increment in the body frame)

omega starts at 0, where `exp_so3` is gradient-safe (double-where Taylor branch). Compared with the
reference's raw axis-angle (pre-rotated starts, axis-angle initialised U[0, 1)^3), this never goes
near the axis-angle singularity at |omega| = 2 pi and keeps the gradient map of exp close to the
identity, so Adam's per-coordinate steps are close to rotations by lr radians about world (or body)
axes. The translation is the pose's translation itself (not an SE(3) exponential), so its units
are metres and Adam's lr is a step in metres.

Translation init: uniform in the symmetric box center_world + U[-init_trans_m, init_trans_m]^3
(the reference draws U[0, 0.1)^3, a box biased to the positive octant; a symmetric box of the same
width is unbiased).

The optimiser is an argument (`optimizer`, default `optim.adam(cfg.lr)`). One optimiser
updates the stacked (M, 3) leaves of all starts at once; for an elementwise optimiser (Adam, SGD,
momentum) that is exactly M independent runs sharing a step count. (An optimiser that mixes
coordinates, e.g. with a global-norm clip, would couple the starts; vmapping it per start would
not, but changes Adam's float32 results in the last bits, so the stacked form is kept.) Leaves
of its state whose leading axis has length n_starts are per start; others (a step count) are
shared.

Pruning (optional, `prune_to`): all n_starts run `prune_after` iterations; the `prune_to` starts
with the lowest energy then continue, with their optimiser state (sliced leaf by leaf with
`jax.tree_util.tree_map`), for the remaining n_iters - prune_after iterations. Many cheap short
starts cover SO(3) better than a few long ones for the same compute.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ndfjax import optim, se3

_PARAMETRISATIONS = ("left", "right")


@dataclasses.dataclass(frozen=True)
class PoseOptConfig:
    """Settings of the multi-start pose optimiser (all static: they shape the computation).

    Attributes:
      n_starts: number of random starts M. 10, the reference's, until the GPU benchmark
        (experiments/bench_pose_opt.py: quality and time against M and pruning) says otherwise.
      n_iters: optimiser iterations per start (500, as in the reference's longest setting).
      lr: learning rate of the default optimiser (Adam), shared by omega (radians) and t
        (metres); 1e-2 as in the reference.
        Adam moves each coordinate by at most about lr per step, so a start ~pi rad from the
        optimum needs a few hundred steps just to get there.
      init_trans_m: half-width (metres) of the symmetric box around the cloud centre from which the
        initial translations are drawn uniformly.
      parametrisation: "left" (R = exp(omega) @ R0) or "right" (R = R0 @ exp(omega)).
      record_trajectory: if True, PoseOptResult.energy_traj holds every start's energy at every
        iteration (before that iteration's update).
      prune_to: if set, keep only this many starts (the lowest energies) after `prune_after`
        iterations. None: no pruning.
      prune_after: iteration at which to prune (only used when prune_to is set).
    """

    n_starts: int = 10
    n_iters: int = 500
    lr: float = 1e-2
    init_trans_m: float = 0.05
    parametrisation: str = "left"
    record_trajectory: bool = False
    prune_to: int | None = None
    prune_after: int = 50

    def __post_init__(self):
        if self.n_starts < 1:
            raise ValueError(f"n_starts must be >= 1, got {self.n_starts}.")
        if self.n_iters < 1:
            raise ValueError(f"n_iters must be >= 1, got {self.n_iters}.")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}.")
        if self.init_trans_m < 0:
            raise ValueError(f"init_trans_m must be >= 0 metres, got {self.init_trans_m}.")
        if self.parametrisation not in _PARAMETRISATIONS:
            raise ValueError(
                f"parametrisation must be one of {_PARAMETRISATIONS}, got {self.parametrisation!r}."
            )
        if self.prune_to is not None:
            if not 1 <= self.prune_to <= self.n_starts:
                raise ValueError(
                    f"prune_to must be in [1, n_starts={self.n_starts}], got {self.prune_to}; "
                    "use prune_to=None to disable pruning."
                )
            if not 1 <= self.prune_after < self.n_iters:
                raise ValueError(
                    f"prune_after must be in [1, n_iters={self.n_iters}), got {self.prune_after}."
                )

    @property
    def n_final(self) -> int:
        """Number of starts that run to the end (M of PoseOptResult)."""
        return self.n_starts if self.prune_to is None else self.prune_to


class PoseOptResult(NamedTuple):
    """Outcome of `optimize_poses`; M = cfg.n_final (n_starts, or prune_to when pruning).

    Attributes:
      T_all: (M, 4, 4) final pose of every surviving start.
      energy_all: (M,) energy at each final pose (evaluated after the last update).
      best_T: (4, 4) the final pose of lowest energy.
      best_energy: () its energy.
      best_index: () int32 index of the best start into T_all.
      energy_traj: (M, n_iters) energy of each surviving start before each update, or None when
        cfg.record_trajectory is False.
    """

    T_all: jax.Array
    energy_all: jax.Array
    best_T: jax.Array
    best_energy: jax.Array
    best_index: jax.Array
    energy_traj: jax.Array | None


class _Params(NamedTuple):
    omega: jax.Array  # (M, 3) radians, tangent increment on the base rotation
    t: jax.Array  # (M, 3) metres, translation


def _pose(omega: jax.Array, t: jax.Array, R0: jax.Array, parametrisation: str) -> jax.Array:
    """(4, 4) pose of one start from its increment (3,), translation (3,) and base rotation."""
    dR = se3.exp_so3(omega)
    R = dR @ R0 if parametrisation == "left" else R0 @ dR
    return se3.make_T(R, t)


def _nan_to_inf(energy: jax.Array) -> jax.Array:
    # A diverged start (NaN energy) must never be chosen as best or survive pruning.
    return jnp.where(jnp.isnan(energy), jnp.inf, energy)


def optimize_poses(
    energy_fn: Callable[[jax.Array], jax.Array],
    key: jax.Array,
    center_world: jax.Array,
    cfg: PoseOptConfig,
    optimizer: optim.Optimizer | None = None,
) -> PoseOptResult:
    """Minimise energy_fn over SE(3) from cfg.n_starts random starts.

    Args:
      energy_fn: T (4, 4) -> () scalar energy, traceable by JAX (differentiable in T).
      key: PRNG key for the starts.
      center_world: (3,) metres, centre of the translation init box (e.g. the cloud mean).
      cfg: PoseOptConfig (static).
      optimizer: the optimiser, applied to the stacked `_Params` of (M, 3) leaves (static,
        closed over); None: `optim.adam(cfg.lr)`.

    Returns:
      PoseOptResult (see its docstring).
    """
    center_world = jnp.asarray(center_world, jnp.float32)
    if center_world.shape != (3,):
        raise ValueError(f"center_world must have shape (3,), got {center_world.shape}.")
    key_rot, key_trans = jax.random.split(key)
    M = cfg.n_starts
    R0 = jax.vmap(se3.random_rotation)(jax.random.split(key_rot, M))  # (M, 3, 3)
    t_init = center_world + jax.random.uniform(
        key_trans, (M, 3), minval=-cfg.init_trans_m, maxval=cfg.init_trans_m
    )
    params = _Params(omega=jnp.zeros((M, 3), jnp.float32), t=t_init)

    def energy_one(p: _Params, R0_m: jax.Array) -> jax.Array:
        return energy_fn(_pose(p.omega, p.t, R0_m, cfg.parametrisation))

    energy_and_grad = jax.vmap(jax.value_and_grad(energy_one))
    energy_all_starts = jax.vmap(energy_one)
    optimizer = optimizer or optim.adam(cfg.lr)

    def run(params: _Params, state, R0: jax.Array, n: int):
        def body(carry, _):
            params, state = carry
            energy, grads = energy_and_grad(params, R0)  # (m,), _Params of (m, 3)
            updates, state = optimizer.update(grads, state)
            params = optim.apply_updates(params, updates)
            return (params, state), (energy if cfg.record_trajectory else None)

        (params, state), traj = jax.lax.scan(body, (params, state), None, length=n)
        return params, state, traj  # traj: (n, m) or None

    state = optimizer.init(params)
    if cfg.prune_to is None:
        params, state, traj = run(params, state, R0, cfg.n_iters)
    else:
        params, state, traj1 = run(params, state, R0, cfg.prune_after)
        energy_mid = energy_all_starts(params, R0)  # (M,)
        _, keep = jax.lax.top_k(-_nan_to_inf(energy_mid), cfg.prune_to)  # (prune_to,)
        take = lambda x: x[keep]  # noqa: E731
        params = jax.tree_util.tree_map(take, params)
        # Per-start leaves (leading axis M) keep the survivors; shared ones (a count) stay.
        state = jax.tree_util.tree_map(
            lambda x: take(x) if jnp.ndim(x) > 0 and jnp.shape(x)[0] == M else x, state
        )
        R0 = R0[keep]
        params, state, traj2 = run(params, state, R0, cfg.n_iters - cfg.prune_after)
        traj = None if traj1 is None else jnp.concatenate([traj1[:, keep], traj2], axis=0)

    T_all = jax.vmap(_pose, in_axes=(0, 0, 0, None))(
        params.omega, params.t, R0, cfg.parametrisation
    )  # (M_final, 4, 4)
    energy_all = energy_all_starts(params, R0)  # (M_final,)
    best_index = jnp.argmin(_nan_to_inf(energy_all)).astype(jnp.int32)
    return PoseOptResult(
        T_all=T_all,
        energy_all=energy_all,
        best_T=T_all[best_index],
        best_energy=energy_all[best_index],
        best_index=best_index,
        energy_traj=None if traj is None else traj.T,
    )
