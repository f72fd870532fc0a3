"""experiments.real_meshes: meshes read from a package's wheel are copied, checked and listed."""

import json
import zipfile

import trimesh

from experiments import real_meshes


def test_collect_from_a_wheel(tmp_path):
    """A fake wheel stands in for pybullet's (no download, no install)."""
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    src = real_meshes.RealMesh("fake_mug", "mug", "fakedist", "fakedist_data/mug.stl", "z", "MIT")
    missing = real_meshes.RealMesh("absent", "bottle", "nodist", "nodist/b.stl", "z", "MIT")
    mug = trimesh.creation.cylinder(radius=0.04, height=0.1)
    with zipfile.ZipFile(wheels / "fakedist-1.0-py3-none-any.whl", "w") as zf:
        zf.writestr(src.member, trimesh.exchange.stl.export_stl(mug))
    out = tmp_path / "dev"
    cfg = real_meshes.RealMeshesConfig(out=str(out), wheels=str(wheels))
    rows = real_meshes.collect(cfg, sources=(src, missing))
    assert [r["status"] for r in rows] == ["ok", "missing"]
    assert (out / "mug" / "fake_mug.stl").is_file()
    assert "native size, file in m" in rows[0]["detail"]
    assert "pip download --no-deps nodist" in rows[1]["detail"]
    assert json.loads((out / "manifest.json").read_text()) == rows
