"""Crash safety of the whole CLI (SIGKILL at several points, then resume) and matcher robustness."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import matchers

from conftest import TINY_TOWN_ARGS, tiny_town_cli


def h5_contents(path: Path) -> dict:
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda k, o: out.__setitem__(k, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def run_cli(scene: Path, out: Path, kill_at: str | None = None, timeout: int = 600) -> int:
    """Run the CLI in a subprocess (conftest.tiny_town_cli); ``kill_at='stage:count'`` makes it SIGKILL itself there
    (loc_pipeline.runtime.faults)."""
    env = {"LOC_PIPELINE_KILL_AT": kill_at} if kill_at else {}
    return tiny_town_cli(scene, out, env, timeout, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode


@pytest.fixture(scope="module")
def scene(tiny_town):
    """The session's 9-image town (conftest.tiny_town, also test_disk_full's)."""
    return tiny_town


KILL_POINTS = ["extract:6", "match:20", "triangulate:0", "localize:2"]


def test_sigkill_at_several_points_then_resume_matches_clean_run(scene, tiny_town_clean_run, tmp_path):
    clean = tiny_town_clean_run  # run_cli(scene, clean) == 0, once for this test and test_disk_full's
    resumed = tmp_path / "resumed"
    for point in KILL_POINTS:
        assert run_cli(scene, resumed, kill_at=point) == -signal.SIGKILL, point
    assert list(resumed.glob("*.h5.parts")) or list(resumed.glob("*.journal")), "nothing was left to resume from"
    assert run_cli(scene, resumed) == 0
    for path in sorted(clean.glob("*.h5")):
        a, b = h5_contents(path), h5_contents(resumed / path.name)
        assert a.keys() == b.keys(), path.name
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{path.name}:{key}")
    assert not list(resumed.glob("*.parts")) and not list(resumed.glob("*.partial"))
    ra = [line.split() for line in (clean / "results.txt").read_text().splitlines()]
    rb = [line.split() for line in (resumed / "results.txt").read_text().splitlines()]
    assert [r[0] for r in ra] == [r[0] for r in rb]
    np.testing.assert_allclose(np.array([r[1:] for r in ra], float), np.array([r[1:] for r in rb], float),
                               atol=1e-6)


PRUNERS = {name: None for name in ("lecot", "oanet", "cne", "nearest_neighbor")}


def model(name):
    if PRUNERS[name] is None:
        torch.manual_seed(0)
        conf = {} if name == "nearest_neighbor" else {"weights": "random", "small_input": "nn"}
        if name == "lecot":
            conf["prosac_order"] = "decision"  # its default, 'fitted', reads its weights from a weights file
        PRUNERS[name] = matchers.get(name)(conf).eval()
    return PRUNERS[name]


@st.composite
def pair_inputs(draw):
    n0 = draw(st.sampled_from([0, 1, 7, 8, 9, 31, 32, 33]) | st.integers(0, 96))
    n1 = draw(st.sampled_from([0, 1, 7, 8]) | st.integers(0, 96))
    dim = draw(st.integers(2, 64))
    geometry = draw(st.sampled_from(["random", "line", "identical"]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2 ** 16)))

    def kpts(n):
        if geometry == "line":
            t = torch.rand(n, 1, generator=g)
            return torch.cat([t * 600, t * 300 + 10], 1)[None]
        if geometry == "identical":
            return torch.full((1, n, 2), 123.0)
        return (torch.rand(1, n, 2, generator=g) * 600)

    def desc(n):
        return torch.nn.functional.normalize(torch.randn(1, dim, n, generator=g), dim=1)

    return {"keypoints0": kpts(n0), "keypoints1": kpts(n1), "descriptors0": desc(n0), "descriptors1": desc(n1),
            "image_size0": torch.tensor([[640.0, 480.0]]), "image_size1": torch.tensor([[640.0, 480.0]])}


@pytest.mark.parametrize("name", list(PRUNERS))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=pair_inputs())
def test_any_input_gives_well_formed_matches(name, data):
    out = model(name)(data)
    n0, n1 = data["keypoints0"].shape[1], data["keypoints1"].shape[1]
    m = out["matches0"]
    assert m.shape == (1, n0) and not m.dtype.is_floating_point
    assert ((m == -1) | ((m >= 0) & (m < n1))).all()
    s = out["matching_scores0"]
    assert s.shape == (1, n0) and torch.isfinite(s).all()


@pytest.mark.parametrize("name", list(PRUNERS))
def test_same_inputs_same_matches(name):
    g = torch.Generator().manual_seed(7)
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, 200, generator=g), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 128, 180, generator=g), dim=1)
    data = {"keypoints0": torch.rand(1, 200, 2, generator=g) * 600, "keypoints1": torch.rand(1, 180, 2, generator=g) * 600,
            "descriptors0": d0, "descriptors1": d1, "image_size0": torch.tensor([[640.0, 480.0]]),
            "image_size1": torch.tensor([[640.0, 480.0]])}
    a, b = model(name)(data), model(name)(data)
    assert torch.equal(a["matches0"], b["matches0"]) and torch.equal(a["matching_scores0"], b["matching_scores0"])


def test_second_run_on_one_folder_is_refused_until_the_first_dies(scene, tmp_path):
    """Two runs on one --outputs: the second exits at once naming the first; after kill -9 a new run resumes."""
    out = tmp_path / "shared-out"
    cmd = [sys.executable, "-m", "loc_pipeline.localize", "--data-dir", str(scene), "--outputs", str(out),
           *TINY_TOWN_ARGS]
    env = {**os.environ, "LOC_PIPELINE_FLUSH_ITEMS": "4", "LOC_PIPELINE_PAUSE_AT": "match:8"}
    first = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in first.stderr:
            if "paused at match:" in line:
                break
        else:
            pytest.fail(f"the first run ended (rc {first.wait()}) before it reached the match stage")
        second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert second.returncode != 0
        assert str(out) in second.stderr and f"pid {first.pid}" in second.stderr, second.stderr
        assert first.poll() is None, "the refused run must not disturb the running one"
    finally:
        first.kill()
        first.wait()
    assert first.returncode == -signal.SIGKILL
    assert list(out.glob("*.h5.parts")), "the killed run left nothing to resume from"
    assert run_cli(scene, out) == 0
    assert (out / "results.txt").exists() and not list(out.glob("*.parts"))
