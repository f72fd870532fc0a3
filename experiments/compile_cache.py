"""JAX's persistent compilation cache for the `python -m experiments.*` programs.

A program's first solve compiles the jitted policy (about 7 s of the main job's first task on
a 2-core CPU, BENCHMARKS.md); with the cache on, a later process that compiles the same
programs (same shapes, settings, JAX version and machine) loads them from disk instead. The
cached executables are the ones XLA compiled, so results do not change.

It is process-wide JAX state, so only the programs' command lines turn it on (`--compile-cache
DIR|off`, default `default_dir()`; `experiments.bench_solve`, which times compilation, defaults
to off); the library never does. Programs called as functions
(`main(cfg)`, as the tests do) leave it off unless their config names a folder.
"""

from __future__ import annotations

import os
import pathlib
import sys

OFF = "off"


def default_dir() -> str:
    """`$NDFJAX_COMPILE_CACHE` if set (a folder, or "off"), else ~/.cache/ndfjax/jax (under
    `$XDG_CACHE_HOME` when that is set)."""
    env = os.environ.get("NDFJAX_COMPILE_CACHE")
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return str(pathlib.Path(base) / "ndfjax" / "jax")


def add_argument(parser, default: str | None = None) -> None:
    """Adds `--compile-cache DIR|off` to an argparse parser (default: `default_dir()`)."""
    default = default_dir() if default is None else default
    parser.add_argument(
        "--compile-cache", default=default, metavar="DIR|off",
        help="JAX's persistent compilation cache: a folder (created if missing) or 'off' "
             f"(default {default}; $NDFJAX_COMPILE_CACHE sets the default folder)")


def enable(path: str, strict: bool | None = None) -> str | None:
    """Turns the persistent cache on in `path` (every compiled program is cached, however fast
    it compiled); "off" or "" leaves JAX as it is. Returns the folder used, or None.

    Args:
      path: a folder (created if missing), "off" or "".
      strict: raise when the folder cannot be used (default: only when `path` is not
        `default_dir()`; the default folder that cannot be created gives a warning on stderr and
        the program runs on without a cache, since the user did not ask for it).

    Raises:
      ValueError: `path` exists and is not a folder, or cannot be created (strict).
    """
    if not path or path == OFF:
        return None
    if strict is None:
        strict = path != default_dir()
    folder = pathlib.Path(path).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        msg = (f"--compile-cache {path!r}: cannot use it as a folder ({err}); give a writable "
               "folder or 'off'.")
        if strict:
            raise ValueError(msg) from err
        print(f"warning: {msg} Running without a compilation cache.", file=sys.stderr)
        return None
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_compilation_cache_dir", str(folder))
    # The policy's many small jitted helpers compile in well under JAX's default 1 s threshold
    # but add up to seconds on a first call; cache them all.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compilation_cache.reset_cache()  # JAX decides once whether a cache is used: decide again
    return str(folder)
