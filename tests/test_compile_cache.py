"""experiments.compile_cache: the programs' persistent JAX compilation cache (issue 19 item 4)."""

import os
import subprocess
import sys
import textwrap

import pytest

from experiments import compile_cache

# One process compiles a jitted function with the cache in a folder; a second process compiles
# the same function. JAX's own monitoring events say whether the second one hit the cache.
_CHILD = textwrap.dedent("""
    import sys
    import jax
    import jax.numpy as jnp
    from experiments import compile_cache

    hits = []
    jax.monitoring.register_event_listener(
        lambda name, **kw: hits.append(name) if name.endswith("cache_hits") else None)
    assert compile_cache.enable(sys.argv[1]) == sys.argv[1]
    f = jax.jit(lambda x: jnp.sin(x) @ x.T + 3.0)
    print(float(f(jnp.ones((7, 5))).sum()), len(hits))
""")


def _run_child(folder) -> tuple[float, int]:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(folder)], capture_output=True,
                         text=True, env=env, timeout=300,
                         cwd=os.path.dirname(os.path.dirname(__file__)))
    assert out.returncode == 0, out.stderr[-2000:]
    value, hits = out.stdout.split()
    return float(value), int(hits)


def test_second_process_loads_the_compiled_program(tmp_path):
    folder = tmp_path / "jax-cache"
    v1, hits1 = _run_child(folder)
    assert hits1 == 0 and any(folder.iterdir()), "the first process writes the cache"
    v2, hits2 = _run_child(folder)
    assert hits2 >= 1, "the second process should load the program from the cache"
    assert v2 == v1  # the same executable: bitwise the same result


def test_off_changes_nothing_and_bad_folders_are_refused(tmp_path, monkeypatch, capsys):
    import jax

    before = jax.config.jax_compilation_cache_dir
    assert compile_cache.enable("off") is None and compile_cache.enable("") is None
    assert jax.config.jax_compilation_cache_dir == before
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("x")
    with pytest.raises(ValueError, match="cannot use it as a folder"):
        compile_cache.enable(str(not_a_folder))
    assert jax.config.jax_compilation_cache_dir == before
    # The default folder (not asked for) that cannot be made: a warning, no cache, no error.
    monkeypatch.setenv("NDFJAX_COMPILE_CACHE", str(not_a_folder))
    assert compile_cache.enable(compile_cache.default_dir()) is None
    assert "Running without a compilation cache" in capsys.readouterr().err
    assert jax.config.jax_compilation_cache_dir == before
    monkeypatch.setenv("NDFJAX_COMPILE_CACHE", "off")
    assert compile_cache.default_dir() == "off"
    monkeypatch.delenv("NDFJAX_COMPILE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache.default_dir() == str(tmp_path / "ndfjax" / "jax")
