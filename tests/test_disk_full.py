"""A full disk is an error, not a crash: one line naming the file, exit 2, no half-written file, and a rerun
after freeing space resumes to the outputs of a clean run.

The CLI test writes to a real small filesystem (a tmpfs, mounted by the test; skipped where mounting is not
permitted); the stage tests give the writers a disk whose writes fail with ENOSPC after a byte budget.
"""
import errno
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from loc_pipeline import extract
from loc_pipeline.formats import io
from loc_pipeline.formats.h5store import H5Writer
from loc_pipeline.formats.io import DiskFullError, h5_differences

from conftest import tiny_town_cli


@pytest.fixture(scope="module")
def scene(tiny_town):
    """The session's 9-image town (conftest.tiny_town, also test_reliability's)."""
    return tiny_town


def cli(scene: Path, out: Path) -> subprocess.CompletedProcess:
    """The CLI at 512 keypoints, items flushed every 4 (conftest.tiny_town_cli)."""
    return tiny_town_cli(scene, out, capture_output=True, text=True)


def mount_tmpfs(mount_point: Path, size: str) -> None:
    """A tmpfs of ``size`` at ``mount_point``, or skip the test where mounting is not permitted."""
    mount_point.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount_point)],
                              capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip("a small tmpfs: no 'mount' command here")
    if done.returncode != 0:
        pytest.skip(f"a small tmpfs: mounting one is not permitted here ({done.stderr.strip()})")


@pytest.fixture
def small_fs(tmp_path):
    """A 2 MiB tmpfs at ``tmp_path/fs``; ``small_fs.resize(MiB)`` grows it (frees space)."""
    mount_point = tmp_path / "fs"
    mount_tmpfs(mount_point, "2m")

    class SmallFS:
        path = mount_point

        @staticmethod
        def resize(mib: int) -> None:
            subprocess.run(["mount", "-o", f"remount,size={mib}m", str(mount_point)], check=True)

    yield SmallFS
    subprocess.run(["umount", "-l", str(mount_point)], check=False)


def assert_disk_full_reported(run: subprocess.CompletedProcess, out: Path) -> None:
    assert run.returncode == 2, (run.returncode, run.stderr[-3000:])
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("error: no space left on the device writing " + str(out)), last
    assert "MiB free in " + str(out) in last and "rerun the same command: it resumes" in last, last
    assert "Traceback" not in run.stderr, run.stderr[-3000:]
    assert not list(out.rglob("*.partial")), "a half-written file was left behind"


def test_cli_on_a_full_tmpfs_exits_2_and_resumes_to_the_clean_run(scene, small_fs, tiny_town_clean_run):
    clean = tiny_town_clean_run  # cli(scene, clean).returncode == 0, once for this test and test_reliability's
    out = small_fs.path / "out"
    first = cli(scene, out)
    assert_disk_full_reported(first, out)
    assert ".h5.parts/part-" in first.stderr.splitlines()[-1], "2 MiB should fill up while extracting"
    assert list(out.glob("*.h5.parts/part-*.h5")), "the parts finished before the disk filled up must stay"
    small_fs.resize(5)
    second = cli(scene, out)
    assert_disk_full_reported(second, out)
    assert ".h5.parts" not in second.stderr.splitlines()[-1].split(" (")[0], "5 MiB should fill up in the merge"
    assert list(out.glob("*.h5.parts/part-*.h5"))
    small_fs.resize(64)
    assert cli(scene, out).returncode == 0
    for path in sorted(clean.glob("*.h5")):
        assert h5_differences(path, out / path.name) == [], path.name
    assert (out / "results.txt").read_text() == (clean / "results.txt").read_text()
    assert not list(out.rglob("*.parts")) and not list(out.rglob("*.partial"))


@pytest.fixture
def disk_budget(monkeypatch):
    """``disk_budget(n)``: every ``os.pwrite`` (the h5 writers' only write) fails with ENOSPC after n bytes."""
    real = os.pwrite
    left = {"bytes": None}

    def pwrite(fd, data, offset):
        if left["bytes"] is not None:
            if left["bytes"] <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            data = memoryview(data)[:left["bytes"]]
            left["bytes"] -= len(data)
        return real(fd, data, offset)

    monkeypatch.setattr(os, "pwrite", pwrite)
    return lambda n: left.__setitem__("bytes", n)


def test_extract_stage_on_a_full_disk_raises_and_resumes(scene, tmp_path, disk_budget, monkeypatch):
    monkeypatch.setenv("LOC_PIPELINE_FLUSH_ITEMS", "3")
    conf = {"max_keypoints": 256}
    images = scene / "images_upright"
    clean = extract.main(conf, images, tmp_path / "clean" / "features.h5")
    target = tmp_path / "full" / "features.h5"
    disk_budget(1_500_000)
    written = r"writing .*features\.h5\.parts/part-\d+\.h5 \(\d+\.\d MiB of it written, "
    with pytest.raises(DiskFullError, match=written):
        extract.main(conf, images, target)
    assert list(target.parent.glob("*.parts/part-*.h5")) and not list(target.parent.rglob("*.partial"))
    disk_budget(None)
    extract.main(conf, images, target)
    assert h5_differences(clean, target) == []


def test_merge_on_a_full_disk_keeps_the_parts_and_resumes(tmp_path, disk_budget):
    rng = np.random.default_rng(0)
    items = [(f"db/{i:03d}.jpg", {"keypoints": rng.random((4000, 2))}) for i in range(12)]
    clean = H5Writer(tmp_path / "clean.h5", {"x": 1}, "features", flush_items=4)
    for name, data in items:
        clean.add(name, data)
    clean.finalize()
    path = tmp_path / "full.h5"
    writer = H5Writer(path, {"x": 1}, "features", flush_items=4)
    for name, data in items:
        writer.add(name, data)
    writer.flush()
    disk_budget(200_000)
    with pytest.raises(DiskFullError, match="full.h5 "):
        writer.finalize()
    assert not path.exists() and not list(tmp_path.glob("*.partial"))
    assert len(list((tmp_path / "full.h5.parts").glob("part-*.h5"))) == 3
    disk_budget(None)
    resumed = H5Writer(path, {"x": 1}, "features")
    assert resumed.done == {name for name, _ in items}
    resumed.finalize()
    assert h5_differences(tmp_path / "clean.h5", path) == []


def test_text_writer_on_a_full_disk_names_the_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(DiskFullError, match=r"writing .*results\.txt \(\d+\.\d MiB free in .*\); .*rerun"):
        io.atomic_write_text(tmp_path / "results.txt", "q 1 0 0 0 0 0 0\n")
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_outside_the_writers_is_reported_too(tmp_path, monkeypatch, capsys):
    from loc_pipeline import localize

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "results.txt.journal"))

    monkeypatch.setattr(localize, "run_locked", full)
    assert localize.main(["--outputs", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: no space left on the device writing {tmp_path}"), err


def test_a_model_truncated_by_a_full_disk_is_refused(tmp_path):
    """pycolmap's ``Reconstruction.write`` truncates files on a full disk without an error; ``write_model``
    checks the sizes, removes the model and raises DiskFullError."""
    import pycolmap
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[500, 320, 240]))
    rng = np.random.default_rng(0)
    for xyz in rng.random((3000, 3)):
        rec.add_point3D(xyz, pycolmap.Track(), np.zeros(3, np.uint8))
    io.write_model(rec, tmp_path / "roomy")
    assert pycolmap.Reconstruction(str(tmp_path / "roomy")).num_points3D() == 3000
    mount_point = tmp_path / "fs"
    mount_tmpfs(mount_point, "64k")
    try:
        with pytest.raises(DiskFullError, match=r"writing .*points3D\.bin .*pycolmap wrote \d+ of its \d+ bytes"):
            io.write_model(rec, mount_point)
        assert not list(mount_point.glob("*.bin"))
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
