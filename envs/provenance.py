"""What produced a result: package versions and machine, stamped into result and digest files.

Results are reproducible bit for bit only on one build of the simulator and solvers: a newer
MuJoCo settles a dropped mug a few millimetres elsewhere, a newer QP solver rounds differently,
a newer mesh library triangulates a procedural object differently. So every evaluation results
file (`envs.eval_results.write_results`, key "environment") and every digest file of the
refactor checks (`scripts/replay_check.py`, `scripts/ik_check.py`) says what it was made with,
and the readers name the packages that differ when a comparison or a replay does not repeat.

    env = provenance.environment()          # {"packages": {...}, "python": ..., "machine": ...}
    provenance.differences(old_env, env)    # ["mujoco 4.0.1 -> 4.2.0", ...]; [] if the same

Versions are read from the installed distributions' metadata (`importlib.metadata`; nothing is
imported), the commit from `git` where the code runs from a checkout.
"""

from __future__ import annotations

import pathlib
import platform
import sys

# The packages whose version can change a result of this project (simulation, kinematics, QP
# solving, meshes, the network), in the order they are printed.
PACKAGES = ("ndfjax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "mink", "daqp", "qpsolvers",
            "numpy", "scipy", "trimesh", "manifold3d", "PyMCubes")


_ROOT = pathlib.Path(__file__).resolve().parents[1]


def ndfjax_version() -> str:
    """ndfjax's version: the installed distribution's, else the checkout's pyproject.toml (a
    checkout used through PYTHONPATH, as on the GPU machine), else "unknown"."""
    from importlib import metadata

    try:
        return metadata.version("ndfjax")
    except metadata.PackageNotFoundError:
        pass
    try:
        import tomllib

        return str(tomllib.loads((_ROOT / "pyproject.toml").read_text())["project"]["version"])
    except (OSError, KeyError, ValueError):
        return "unknown"


def git_commit() -> str | None:
    """The checkout's commit (with "+changes" if tracked files differ from it), or None where
    this is not a git checkout or git is missing."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(_ROOT), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(_ROOT), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """{distribution: version, None where it is not installed}; ndfjax's by `ndfjax_version`."""
    from importlib import metadata

    out = {}
    for name in packages:
        try:
            out[name] = ndfjax_version() if name == "ndfjax" else metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def environment() -> dict:
    """Package versions, the checkout's commit, Python and the machine (plain JSON data)."""
    return {"packages": package_versions(),
            "commit": git_commit(),
            "python": platform.python_version(),
            "machine": f"{platform.system()} {platform.machine()}",
            "processor": _processor()}


def _processor() -> str:
    """The CPU's model name where Linux says it (the physics rounds alike on one CPU model)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def differences(recorded: dict | None, current: dict) -> list[str]:
    """Human-readable differences between two `environment()` values ("mujoco 4.0.1 -> 4.2.0");
    a file written before environments were recorded (`recorded` None or empty) gives one entry
    saying so."""
    if not recorded:
        return ["the file does not say which packages made it (written before ndfjax recorded "
                "them)"]
    out = []
    old, new = recorded.get("packages", {}), current.get("packages", {})
    for name in sorted(set(old) | set(new), key=lambda n: (n not in PACKAGES, n)):
        if old.get(name) != new.get(name):
            out.append(f"{name} {old.get(name) or 'absent'} -> {new.get(name) or 'absent'}")
    for key in ("python", "machine", "processor"):  # (the commit differs by design: not listed)
        if recorded.get(key) != current.get(key):
            out.append(f"{key} {recorded.get(key)} -> {current.get(key)}")
    return out


def describe_differences(recorded: dict | None, current: dict | None = None) -> str:
    """One sentence for messages: what differs from the recording's environment, or that
    nothing does."""
    diff = differences(recorded, environment() if current is None else current)
    if not diff:
        return "recorded with the same packages on the same kind of machine"
    return "recorded with other packages or another machine: " + "; ".join(diff)


def digests_note(recorded: dict | None, how_to_record: str) -> str:
    """For the digest checks' `compare`: "" when the digests were recorded with this machine's
    packages, else a sentence naming the differences (changed digests are then expected from
    them alone) and `how_to_record` a valid baseline."""
    diff = differences(recorded, environment())
    if not diff:
        return ""
    return ("the digests were recorded with other packages or on another machine ("
            + "; ".join(diff) + f"): changes are expected from that alone; {how_to_record}, "
            "then compare")


if __name__ == "__main__":  # python -m envs.provenance: print this machine's environment
    import json

    json.dump(environment(), sys.stdout, indent=1)
    print()
