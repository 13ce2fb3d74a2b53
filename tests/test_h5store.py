"""Crash-safe h5 writing: parts survive an interruption, resume skips them, the merge equals a clean run."""
import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from loc_pipeline.formats.h5store import H5Writer
from loc_pipeline.formats.io import list_h5_names


def items(n):
    rng = np.random.default_rng(0)
    return [(f"db/{i:03d}.jpg", {"keypoints": rng.random((5, 2)).astype(np.float32)}) for i in range(n)]


def dump(path):
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, o: out.__setitem__(k, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def test_resume_after_interruption_gives_identical_file(tmp_path):
    clean = tmp_path / "clean.h5"
    w = H5Writer(clean, {"c": 1}, "features", flush_items=3)
    for name, data in items(10):
        w.add(name, data)
    w.finalize()

    resumed = tmp_path / "resumed.h5"
    w = H5Writer(resumed, {"c": 1}, "features", flush_items=3)
    for name, data in items(10)[:7]:
        w.add(name, data)
    del w
    assert not resumed.exists()
    w = H5Writer(resumed, {"c": 1}, "features", flush_items=3)
    assert w.done == {n for n, _ in items(6)}
    for name, data in items(10):
        if name not in w.done:
            w.add(name, data)
    w.finalize()
    a, b = dump(clean), dump(resumed)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not resumed.with_name("resumed.h5.parts").exists()


def test_adding_to_a_final_file_keeps_old_items(tmp_path):
    path = tmp_path / "f.h5"
    w = H5Writer(path, {"c": 1}, "features")
    w.add("db/a.jpg", {"keypoints": np.ones((2, 2))})
    w.finalize()
    w = H5Writer(path, {"c": 1}, "features")
    assert "db/a.jpg" in w.done
    w.add("query/b.jpg", {"keypoints": np.zeros((3, 2))})
    w.finalize()
    assert list_h5_names(path) == ["db/a.jpg", "query/b.jpg"]
    with h5py.File(path) as f:
        assert json.loads(f.attrs["config"]) == {"c": 1}


WRITER_SCRIPT = """
import sys, numpy as np
from loc_pipeline.formats.h5store import H5Writer
w = H5Writer(sys.argv[1], {"c": 1}, "features", flush_items=1)
for i in range(100000):
    w.add(f"db/{i:06d}.jpg", {"keypoints": np.full((50, 2), i, np.float32)})
"""


def test_sigkill_mid_write_leaves_only_complete_parts(tmp_path):
    path = tmp_path / "k.h5"
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(path)])
    parts = tmp_path / "k.h5.parts"
    deadline = time.time() + 60
    while time.time() < deadline and (not parts.exists() or len(list(parts.glob("part-*.h5"))) < 20):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    w = H5Writer(path, {"c": 1}, "features")
    assert len(w.done) >= 20
    w.finalize()
    with h5py.File(path) as f:
        for name in list_h5_names(path):
            assert (f[name]["keypoints"][()] == int(name[3:9])).all()


def test_writers_with_part_prefixes_share_one_output(tmp_path):
    """The Ray executor's layout: tasks add prefixed parts side by side, the driver's writer merges them all."""
    config = {"k": 1}
    data = items(10)
    a = H5Writer(tmp_path / "out.h5", config, "features", flush_items=2, part_prefix="ray-a")
    b = H5Writer(tmp_path / "out.h5", config, "features", flush_items=2, part_prefix="ray-b")
    for i, (name, d) in enumerate(data):
        (a if i % 2 else b).add(name, d)
    a.flush(), b.flush()
    again = H5Writer(tmp_path / "out.h5", config, "features", part_prefix="ray-a")
    assert again.done == {name for i, (name, _) in enumerate(data) if i % 2}, "resumes from its own parts only"
    with pytest.raises(RuntimeError, match="only adds parts"):
        again.finalize()
    H5Writer(tmp_path / "out.h5", config, "features").finalize()
    reference = H5Writer(tmp_path / "ref.h5", config, "features")
    for name, d in data:
        reference.add(name, d)
    reference.finalize()
    merged, expected = dump(tmp_path / "out.h5"), dump(tmp_path / "ref.h5")
    assert merged.keys() == expected.keys() and all(np.array_equal(merged[k], expected[k]) for k in merged)
    assert not (tmp_path / "out.h5.parts").exists()
