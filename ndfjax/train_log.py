"""The JSON-lines training log and its curves (loss, accuracy, evaluation IoU against step).

`JsonlLog` appends one JSON object per line and flushes it at once, so a crash loses at most the
line being written (`read_log` skips a truncated last line). `plot_curves` draws a log into a
PNG (matplotlib, Agg backend, imported only when plotting). Used by `ndfjax.train`,
`ndfjax.don` and `ndfjax.pretrained.export_weights`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import jax

from ndfjax import checkpoint


class JsonlLog:
    """Appends one JSON object per line, flushed at once; a context manager that closes on exit.

    Only process 0 writes when several processes train together.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = None
        if jax.process_index() == 0:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a")

    def write(self, record: Mapping) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(checkpoint.to_jsonable(dict(record))) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def read_log(log_path: str | os.PathLike) -> list[dict]:
    """The records of a JSON-lines log (a truncated last line, from a crash, is skipped)."""
    out = []
    for line in Path(log_path).read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def plot_curves(log_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Plots training loss / accuracy and evaluation IoU against step into a PNG (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_log(log_path)
    train = [r for r in records if "loss" in r]
    evals = [r for r in records if "eval" in r]
    fig, (ax_l, ax_i) = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps = [r["step"] for r in train]
        ax_l.plot(steps, [r["loss"] for r in train], label="BCE loss")
        ax_l.set_yscale("log")
        ax_a = ax_l.twinx()
        ax_a.plot(steps, [r["acc"] for r in train], color="tab:orange", alpha=0.6, label="accuracy")
        ax_a.set_ylabel("accuracy")
        ax_l.legend(loc="upper left")
        ax_a.legend(loc="upper right")
    ax_l.set_xlabel("step")
    ax_l.set_ylabel("loss (nats)")
    ax_l.set_title("training")
    if evals:
        names = sorted({k for r in evals for k in r["eval"] if not k.endswith("/n")})
        for name in names:
            pts = [(r["step"], r["eval"][name]) for r in evals if name in r["eval"]]
            ax_i.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
        ax_i.legend(fontsize=7)
    ax_i.set_xlabel("step")
    ax_i.set_ylabel("IoU (p > 0.5)")
    ax_i.set_ylim(0.0, 1.0)
    ax_i.set_title("evaluation, test instances")
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path
