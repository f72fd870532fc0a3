"""The device-call helper scripts that run here too (bash, no GPU needed)."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import tarfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_side_by_side_runs_jobs_apart_and_packs_them_into_pieces(tmp_path):
    """Two jobs, each with its own OUT and memory share; a 20-MB file forces two 16-MB pieces,
    which put together give back every file byte for byte (a device call returns at most 8
    files of 16 MiB, so the pieces must stay under 16,000,000 bytes)."""
    out = tmp_path / "out"
    out.mkdir()
    payload = bytes(range(256)) * (20_000_000 // 256)
    (tmp_path / "payload.bin").write_bytes(payload)
    jobs = [f"cp {tmp_path / 'payload.bin'} $OUT/big.bin; "
            "echo $XLA_PYTHON_CLIENT_MEM_FRACTION > $OUT/frac",
            "echo two > $OUT/small.txt; exit 3"]
    res = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_side_by_side.sh"), *jobs],
                         env={**os.environ, "OUT": str(out)}, cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "job2: rc 3" in res.stdout  # a failing job is reported, the others still packed
    pieces = sorted(out.glob("bundle.tar.part_*"))
    assert len(pieces) == 2 and all(p.stat().st_size <= 16_000_000 for p in pieces)
    assert not list(out.glob("job*"))  # only the pieces come back
    whole = tmp_path / "whole.tar"
    whole.write_bytes(b"".join(p.read_bytes() for p in pieces))
    dest = tmp_path / "dest"
    with tarfile.open(whole) as tf:
        # our own archive; the "data" filter where this Python has it (3.11.4+)
        tf.extractall(dest, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
    assert (dest / "job1" / "big.bin").read_bytes() == payload
    assert (dest / "job1" / "frac").read_text().strip() == "0.45"  # 0.9 / two jobs
    assert (dest / "job2" / "small.txt").read_text().strip() == "two"
    assert (dest / "job2" / "side.log").exists()


def test_side_by_side_without_jobs_says_how_to_call_it(tmp_path):
    res = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_side_by_side.sh")],
                         env={**os.environ, "OUT": str(tmp_path)}, cwd=tmp_path,
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "usage" in res.stderr


@pytest.mark.skipif(shutil.which("xz") is None, reason="tar -J needs xz")
def test_setup_unpacks_the_carried_packages_once(tmp_path):
    """gpu_setup.sh sourced twice with the same archive unpacks it once (a file removed from
    .site in between stays removed); a different archive is unpacked again."""
    src = tmp_path / "src"
    src.mkdir()

    def pack(text):
        (src / "pkg.txt").write_text(text)
        with tarfile.open(tmp_path / ".site_eval.tar.xz", "w:xz") as tf:
            tf.add(src / "pkg.txt", arcname="pkg.txt")

    def source():
        res = subprocess.run(["bash", "-c", f"source {ROOT / 'scripts' / 'gpu_setup.sh'}"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0 and "packages from .site_eval.tar.xz" in res.stdout, res

    pack("one")
    source()
    assert (tmp_path / ".site" / "pkg.txt").read_text() == "one"
    (tmp_path / ".site" / "pkg.txt").unlink()
    source()
    assert not (tmp_path / ".site" / "pkg.txt").exists()
    pack("two, a longer file")  # another size: another stamp
    source()
    assert (tmp_path / ".site" / "pkg.txt").read_text() == "two, a longer file"


if __name__ == "__main__":
    pytest.main([__file__, "-v"])
