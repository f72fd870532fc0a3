"""Choose the approach and release of a place by simulation (issue 16, item 4).

A mug's handle must thread the 1 cm peg. The simulated place check (envs/sim_check.py) tries
each place candidate with the task's nominal approach; this module tries every candidate with
each of the task's approach variants (`Task.variants`, data of the task module: e.g. the mug's
`approach_variants` in envs/tasks/mug_on_rack.py: other offsets along the peg, the line tilted,
from slightly above, the release deeper along the peg or lower; tasks without variants have only
the nominal one), keeps the (candidate, variant) pairs that the simulation confirms, and hands
the chosen variant of every candidate to the selection and the execution:

* a variant is a pre-place offset (the straight place line comes from the place pose plus it)
  and a release shift (the whole place pose, hand and object, moved by it: the object is
  released there);
* one simulation run per (candidate, variant, shift): the reconstructed object (never the true
  one) starts at the variant's release pose plus its pre-place offset, is carried along the
  whole offset at the speed `approach_m / approach_s` (all runs in the same number of steps, so
  that MJX vmaps them as more rows of one call), released and settles (`sim_check.simulate`);
  the shifts are zero and +-`search_robust_m` along each world axis (the error of the object's
  pose in the hand, 13 mm mean for mugs after the lift on the development seed,
  results/in_hand_motion_reobserve_s0.md);
* a pair is confirmed when its unshifted run passes; the candidate's variant is its confirmed
  variant that passes the most shifted runs (ties: the task's order, the nominal first); with no
  confirmed variant the candidate keeps the nominal one and is ranked failed (tried after the
  others by the selection, never dropped, as in sim_check).

`apply_variants` turns the choice into what the selection and `motions.place` use: the place
starts' motions with the release shift applied (T_rel moved by it in the world) and their
pre-place offsets. Commands and measurements: docs/SIM_CHECK.md "Approach for hanging".
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from envs import scene as scene_lib
from envs import sim_check, tasks
from envs.tasks.protocol import ApproachVariant


class ApproachChoice(NamedTuple):
    """Each place candidate's chosen approach variant.

    Attributes:
      variant_index: (Mp,) int, index into `variants` (0, the nominal, where not simulated).
      variants: the task's variants, the nominal first.
      T_rel: (Mp, 4, 4) the place starts' object motions with the chosen release shift applied.
      preplace_offsets_world: (Mp, 3) the chosen pre-place offsets, world metres.
    """

    variant_index: np.ndarray
    variants: tuple[ApproachVariant, ...]
    T_rel: np.ndarray
    preplace_offsets_world: np.ndarray

    def name(self, i: int) -> str:
        """The chosen variant's name of candidate i."""
        return self.variants[int(self.variant_index[i])].name


def apply_variants(T_rel_all: np.ndarray, variants: tuple[ApproachVariant, ...],
                   variant_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_rel (Mp, 4, 4), pre-place offsets (Mp, 3)) of the candidates with their variants: the
    release shift added to each T_rel's translation (the object, and the hand with it, released
    there), the variant's pre-place offset."""
    T = np.array(T_rel_all, np.float64)
    idx = np.asarray(variant_index, np.int64)
    T[:, :3, 3] += np.stack([variants[k].release_shift_world for k in idx]).reshape(-1, 3)
    offsets = np.stack([variants[k].preplace_offset_world for k in idx]).reshape(-1, 3)
    return T, offsets


def variant_runs(T_world_body_place: np.ndarray, variants: tuple[ApproachVariant, ...],
                 shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The simulation runs of C candidates x V variants x S shifts, in that order.

    Args:
      T_world_body_place: (C, 4, 4) the candidates' body poses at the planned place.
      variants: V approach variants.
      shifts: (S, 3) world translations of the release pose (`sim_check.robust_shifts`).

    Returns:
      (T_release (C*V*S, 4, 4): the place pose moved by the variant's release shift and the
       shift; offsets (C*V*S, 3): the variant's pre-place offset of each run).
    """
    T = np.asarray(T_world_body_place, np.float64)
    C, V, S = len(T), len(variants), len(shifts)
    release = np.stack([v.release_shift_world for v in variants])  # (V, 3)
    off = np.stack([v.preplace_offset_world for v in variants])  # (V, 3)
    T_runs = np.repeat(T, V * S, axis=0)
    moves = release[None, :, None, :] + np.asarray(shifts, np.float64)[None, None, :, :]
    T_runs[:, :3, 3] += np.broadcast_to(moves, (C, V, S, 3)).reshape(-1, 3)
    return T_runs, np.broadcast_to(off[None, :, None, :], (C, V, S, 3)).reshape(-1, 3).copy()


def choose(passed: np.ndarray) -> tuple[int, bool]:
    """(variant index, confirmed) of one candidate from its (V, S) run results (shift 0 first):
    among the variants whose unshifted run passed, the one passing the most runs, the first on
    ties; (0, False) when none passed."""
    passed = np.asarray(passed, bool)
    score = np.where(passed[:, 0], passed.sum(axis=1), -1)
    best = int(np.argmax(score))  # argmax takes the first of equal scores
    return (best, True) if score[best] >= 0 else (0, False)


def check_candidates(scene_cfg: scene_lib.SceneConfig, task: str | tasks.Task,
                     obj: sim_check.SimObject, T_rel_all: np.ndarray, place_energy: np.ndarray,
                     cfg: sim_check.SimCheckConfig
                     ) -> tuple[np.ndarray, dict, ApproachChoice]:
    """The simulated place check with the approach search (module docstring).

    Args: as `sim_check.check_candidates` (cfg.approach_search on).

    Returns:
      (rank (Mp,): RANK_PASSED where a variant was confirmed, RANK_FAILED where none,
       RANK_UNCHECKED where not simulated; a JSON-ready summary: "simulated", "passed",
       "reasons" (the chosen variant's unshifted reason per candidate), "variant" (its name),
       "confirmed" (how many variants were), "score" (its passing runs of "runs_per_variant"),
       "n_variants", "n_runs", "n_boxes", "voxel_m"; the ApproachChoice).
    """
    variants = tasks.get(task).variants(scene_cfg)
    chosen = sim_check.simulated_candidates(T_rel_all, place_energy, cfg.max_candidates)
    rank = np.full(len(place_energy), sim_check.RANK_UNCHECKED, np.int64)
    index = np.zeros(len(place_energy), np.int64)
    shifts = sim_check.robust_shifts(cfg.search_robust_m)
    V, S = len(variants), len(shifts)
    summary = {"simulated": len(chosen), "passed": 0, "reasons": {}, "variant": {},
               "confirmed": {}, "score": {}, "runs_per_variant": S, "n_variants": V,
               "n_runs": len(chosen) * V * S, "n_boxes": len(obj.pieces),
               "voxel_m": obj.voxel_m}
    if chosen:
        cm = sim_check.build_model(scene_cfg, task, obj, cfg,
                                   cfg.max_boxes if cfg.backend == "mjx" else None)
        T_place = np.stack([np.asarray(T_rel_all[i], np.float64) @ obj.T_world_body
                            for i in chosen])
        T_runs, offsets = variant_runs(T_place, variants, shifts)
        outs = sim_check.simulate(cm, T_runs, None, scene_cfg, task, cfg, offsets)
        for j, i in enumerate(chosen):
            runs = outs[j * V * S:(j + 1) * V * S]
            passed = np.array([o.success for o in runs]).reshape(V, S)
            k, ok = choose(passed)
            index[i] = k
            rank[i] = sim_check.RANK_PASSED if ok else sim_check.RANK_FAILED
            key = str(i)
            summary["reasons"][key] = runs[k * S].reason
            summary["variant"][key] = variants[k].name
            summary["confirmed"][key] = int(passed[:, 0].sum())
            summary["score"][key] = int(passed[k].sum())
            summary["passed"] += int(ok)
    T_rel, offs = apply_variants(T_rel_all, variants, index)
    return rank, summary, ApproachChoice(index, variants, T_rel, offs)
