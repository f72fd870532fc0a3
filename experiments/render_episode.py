"""Draw one PNG of a logged episode: query points per stage, energies, outcome, depth images.

    python -m experiments.render_episode PATH.mcap [--out PNG] [--recover]
    python -m experiments.render_episode --demo [--out PNG]   # writes, draws a synthetic episode

Per stage (grasp, place) one row: a 3D scatter of the object cloud (grey), the initial query points
of every start (small, faint), the final query points of every start (coloured by start), the
start the robot EXECUTED (red, larger; the outcome's grasp_index / place_index, chosen by the
candidate selection), the lowest-energy start when it is another one (black rings), and the
demonstration target (green crosses); next to it the energy curves of the starts over iterations
(or a bar chart of final energies when no trajectory was logged), executed start in red, lowest
energy dashed black. Below: the outcome, colour frames of the scene at the grasp and at the final
state (when the log has them), and the depth images. Files that do not record the executed start
are drawn with the lowest-energy start, labelled as such.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import tempfile
import textwrap

import numpy as np

from envs.episode_log import (
    Episode,
    EpisodeLogError,
    QueryRecord,
    read_episode,
    write_synthetic_episode,
)
from envs.episode_reader import RECOVER_HINT


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What to draw.

    Attributes:
      path: the episode `.mcap`; ignored with `demo`.
      out: PNG path; default: next to the episode, `<stem>.png`.
      demo: write a synthetic episode (to a temporary folder) and draw it.
      recover: read a damaged file's intact part instead of failing.
    """

    path: str = ""
    out: str = ""
    demo: bool = False
    recover: bool = False


def _start_colors(n: int):
    """One colour per start; red is left out because it marks the best start."""
    import matplotlib

    tab10 = matplotlib.colormaps["tab10"]
    no_red = [tab10(i) for i in (0, 1, 2, 4, 5, 6, 7, 8, 9)] + [(0.1, 0.1, 0.1, 1.0)]
    if n <= len(no_red):
        return no_red[:n]
    cmap = matplotlib.colormaps["viridis"]
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def _set_equal_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(0), pts.max(0)
    mid, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) + 1e-3
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)


def _highlight(ep: Episode, stage: str, q: QueryRecord) -> tuple[int | None, int | None, str]:
    """(start drawn in red, lowest-energy start drawn as rings or None, the red one's label)."""
    executed = ep.executed_index(stage)
    lowest = q.best_index
    if executed is None:
        if lowest is None:
            return None, None, ""
        return lowest, None, f"lowest energy #{lowest} (executed start not logged)"
    return executed, (lowest if lowest != executed else None), (
        f"executed start #{executed}" + (" (lowest energy)" if lowest == executed else ""))


def _draw_points(ax, ep: Episode, stage: str, q: QueryRecord) -> None:
    everything = []
    if ep.cloud is not None and len(ep.cloud):
        ax.scatter(*ep.cloud.T, s=2, c="0.55", alpha=0.5, label="object cloud", depthshade=False)
        everything.append(ep.cloud)
    red, lowest, red_label = _highlight(ep, stage, q)
    if q.starts_final is not None:
        colors = _start_colors(q.starts_final.shape[0])
        if q.starts_init is not None:
            for m, pts in enumerate(q.starts_init):
                ax.scatter(*pts.T, s=1, color=colors[m], alpha=0.15, depthshade=False,
                           label="starts (initial)" if m == 0 else None)
            everything.append(q.starts_init.reshape(-1, 3))
        first_other = next((m for m in range(q.starts_final.shape[0]) if m != red), None)
        for m, pts in enumerate(q.starts_final):
            if m != red:
                ax.scatter(*pts.T, s=3, color=colors[m], alpha=0.45, depthshade=False,
                           label="starts (final)" if m == first_other else None)
        if lowest is not None:
            ax.scatter(*q.starts_final[lowest].T, s=22, facecolors="none", edgecolors="black",
                       linewidths=0.6, depthshade=False,
                       label=f"lowest energy #{lowest} (not executed)")
        if red is not None:
            ax.scatter(*q.starts_final[red].T, s=9, color="red", depthshade=False,
                       label=red_label)
        everything.append(q.starts_final.reshape(-1, 3))
    if q.target is not None:
        ax.scatter(*q.target.T, s=14, marker="x", color="darkgreen", depthshade=False,
                   label="demo target")
        everything.append(q.target)
    if stage in ep.poses:
        T = ep.poses[stage]
        for axis, color in enumerate(("r", "g", "b")):
            ax.quiver(*T[:3, 3], *(0.05 * T[:3, axis]), color=color, linewidth=2)
    if everything:
        _set_equal_3d(ax, np.concatenate(everything))
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.set_zlabel("z [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(f"{stage}: query points, world frame (colour = start, as in the curves)",
                 fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, 0.94), fontsize=7, markerscale=2,
              framealpha=0.8)


def _draw_energies(ax, ep: Episode, stage: str, q: QueryRecord) -> None:
    red, lowest, red_label = _highlight(ep, stage, q)
    if q.energy_traj is not None:
        colors = _start_colors(q.energy_traj.shape[0])
        for m, curve in enumerate(q.energy_traj):
            if m == red:
                ax.plot(curve, color="red", linewidth=2.2, label=red_label, zorder=4)
            elif m == lowest:
                ax.plot(curve, color="black", linewidth=1.6, linestyle="--", zorder=3,
                        label=f"lowest energy #{m} (not executed)")
            else:
                ax.plot(curve, color=colors[m], linewidth=1, alpha=0.6, zorder=2)
        ax.set_xlabel("iteration")
        ax.set_title(f"{stage}: energy of each start over iterations", fontsize=10)
        ax.legend(fontsize=8)
    elif q.energies is not None:
        colors = ["red" if m == red else "black" if m == lowest else c
                  for m, c in enumerate(_start_colors(len(q.energies)))]
        ax.bar(np.arange(len(q.energies)), q.energies, color=colors)
        ax.set_xlabel("start")
        ax.set_title(f"{stage}: final energy per start (red: {red_label}"
                     + (f"; black: lowest energy #{lowest}" if lowest is not None else "") + ")",
                     fontsize=10)
    else:
        ax.text(0.5, 0.5, "no energies logged", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylabel("energy")
    ax.grid(alpha=0.3)


def _flag(v) -> str:
    return {True: "yes", False: "NO", None: "not evaluated"}[v]


def _outcome_text(ep: Episode) -> str:
    meta = ep.metadata
    lines = [f"task: {meta.get('task', '?')}   seed: {meta.get('seed', '?')}   "
             f"object: {meta.get('object_category', '?')}"]
    o = ep.outcome
    if o is None:
        lines.append("outcome: not logged")
    else:
        lines += [f"grasp success: {_flag(o.get('grasp_success'))}",
                  f"place success (teleport): {_flag(o.get('place_success_teleport'))}",
                  f"place success (physical): {_flag(o.get('place_success_physical'))}",
                  f"failure reason: {o.get('failure_reason') or '-'}"
                  + (f" (note: {note})" if (note := (o.get("metadata") or {}).get("detail"))
                     and not o.get("failure_reason") else "")]
        timings = o.get("timings") or {}
        if timings:
            lines += textwrap.wrap("timings: " + ", ".join(
                f"{k} {v:.2f} s" for k, v in timings.items() if v is not None), 88,
                subsequent_indent="  ")
    if ep.joint_t.size:
        lines.append(f"trajectory: {ep.joint_t.size} joint states, "
                     f"{ep.joint_t[0]:.2f}-{ep.joint_t[-1]:.2f} s sim time")
    for stage, q in ep.queries.items():
        if q.energies is None or q.best_index is None:
            continue
        executed = ep.executed_index(stage)
        lowest = (f"lowest-energy start #{q.best_index} of {len(q.energies)} "
                  f"(energy {q.energies[q.best_index]:.4g})")
        if executed is None:
            lines.append(f"{stage}: {lowest}; executed start not logged")
        elif executed == q.best_index:
            lines.append(f"{stage}: executed start #{executed} = the {lowest}")
        else:
            lines += [f"{stage}: executed start #{executed} (energy {q.energies[executed]:.4g})",
                      f"{' ' * len(stage)}  {lowest}: not executed"]
    if ep.error:
        lines.append(f"EPISODE FAILED: {ep.error.get('type')}: {ep.error.get('message')}")
    if ep.truncated:
        lines.append("FILE DAMAGED: only the intact part was read")
    return "\n".join(lines)


def _colour_shots(ep: Episode) -> list[tuple[str, np.ndarray]]:
    """(title, image) of the colour frames at the grasp and at the final state, if logged."""
    if not ep.rgb:
        return []
    name, rgb = sorted(ep.rgb.items())[0]
    shots = []
    if "grasp" in ep.events:
        t = ep.events["grasp"]
        shots.append((f"{name} at the grasp, t = {t:.2f} s", rgb.at(t)))
    else:
        shots.append(("no grasp reached", np.full_like(rgb.images[0], 255)))
    t = ep.events.get("final", float(rgb.t[-1]))
    shots.append((f"{name} final state, t = {t:.2f} s", rgb.at(t)))
    return shots


def render(ep: Episode, out: str | pathlib.Path) -> pathlib.Path:
    """Draws `ep` into the PNG `out` (written to a temporary name, then renamed) and returns its
    path."""
    import matplotlib.pyplot as plt

    fig = figure(ep)
    out = pathlib.Path(out)
    tmp = out.with_name(f".{out.stem}.partial.png")  # never a half-written PNG under `out`
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out)
    return out


def figure(ep: Episode):
    """The matplotlib Figure of `ep` (see the module docstring); the caller closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = [s for s in ("grasp", "place") if s in ep.queries] or ["grasp"]
    n_cams = len(ep.cameras)
    shots = _colour_shots(ep)
    # Explicit margins, not constrained_layout: that engine mis-measures 3D axes (their labels
    # and legend), which clipped the 3D panels at the left edge and left a wide empty gap before
    # the energy curves. The 3D cell is about as wide as it is tall (a 3D box fills a square), so
    # it uses its whole width; the energy curves take the rest.
    row_h, text_h, depth_h, width = 6.6, 3.6, 2.6, 15.0
    heights = [row_h] * len(stages) + [text_h] + ([depth_h] if shots and n_cams else [])
    height = sum(heights) + 1.0
    fig = plt.figure(figsize=(width, height))
    grid = fig.add_gridspec(len(heights), 2, height_ratios=heights,
                            width_ratios=[1.1, 1], left=0.005, right=0.985,
                            top=1.0 - 0.9 / height, bottom=0.15 / height, wspace=0.1,
                            hspace=0.28)
    for row, stage in enumerate(stages):
        q = ep.queries.get(stage, QueryRecord())
        ax3d = fig.add_subplot(grid[row, 0], projection="3d")
        _draw_points(ax3d, ep, stage, q)
        ax3d.set_box_aspect((1, 1, 1), zoom=1.0)  # the cube fills the cell, labels inside
        _draw_energies(fig.add_subplot(grid[row, 1]), ep, stage, q)
    text_row = len(stages)
    ax_text = fig.add_subplot(grid[text_row, 0])
    ax_text.axis("off")
    ax_text.text(0.0, 1.0, _outcome_text(ep), va="top", ha="left", family="monospace",
                 fontsize=10, transform=ax_text.transAxes)
    if shots:
        sub = grid[text_row, 1].subgridspec(1, len(shots), wspace=0.05)
        for i, (title, img) in enumerate(shots):
            ax = fig.add_subplot(sub[0, i])
            ax.imshow(img)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    if n_cams:
        cell = grid[-1, :] if shots else grid[-1, 1]
        sub = cell.subgridspec(1, n_cams if not shots else max(n_cams, 4))
        for i, (name, cam) in enumerate(sorted(ep.cameras.items())):
            ax = fig.add_subplot(sub[0, i])
            depth = np.where(np.isfinite(cam.depth_m), cam.depth_m, np.nan)
            near = depth[depth < 0.99 * np.nanmax(depth)] if np.isfinite(depth).any() else depth
            vmax = float(np.nanmax(near)) if near.size else None
            ax.imshow(depth, cmap="viridis", vmax=vmax)
            ax.set_title(f"{name} depth [m]", fontsize=8)
            ax.axis("off")
    fig.suptitle(f"episode {pathlib.Path(ep.path).name}", fontsize=12)
    return fig


def main(config: RenderConfig) -> pathlib.Path:
    if config.demo:
        folder = pathlib.Path(tempfile.mkdtemp(prefix="ndfjax_demo_episode_"))
        path = write_synthetic_episode(folder / "demo_episode.mcap", seed=0,
                                       image_wh=(160, 120), n_cloud=1000, n_starts=10,
                                       n_query=100, n_iters=200, record_every=20,
                                       duration_s=2.0, rgb_wh=(160, 120))
        print(f"wrote synthetic episode {path}")
    elif not config.path:
        raise ValueError("give an episode PATH.mcap, or --demo")
    else:
        path = pathlib.Path(config.path)
    try:
        ep = read_episode(path, recover=config.recover)
    except EpisodeLogError as err:  # name the command line's flag, not the function argument
        raise SystemExit(str(err).replace(RECOVER_HINT, "Run again with --recover")) from err
    out = pathlib.Path(config.out) if config.out else path.with_suffix(".png")
    render(ep, out)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", default="", help="episode .mcap file")
    parser.add_argument("--out", default="", help="output PNG (default: <episode>.png)")
    parser.add_argument("--demo", action="store_true", help="draw a synthetic episode")
    parser.add_argument("--recover", action="store_true", help="read a damaged file's intact part")
    args = parser.parse_args()
    main(RenderConfig(path=args.path, out=args.out, demo=args.demo, recover=args.recover))
