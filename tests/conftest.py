"""Shared fixtures: the ../shared data beside the project (skipped with a message where absent)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from loc_pipeline.runtime.cli import configure_process

# The test session owns its process, as a command does: OpenMP's wait policy set before a test module loads torch,
# and pycolmap logging errors only, as in the commands the tests run in this process.
configure_process()

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def pytest_configure(config):
    """``LOC_PIPELINE_TEST_THREADS=N``: run torch on N threads (the second, other-kernel pass uses it)."""
    threads = os.environ.get("LOC_PIPELINE_TEST_THREADS")
    if threads:
        import torch
        torch.set_num_threads(int(threads))


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test saying what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} not found: these tests need the project's ../shared/data folder beside the repo")
    return path


@pytest.fixture
def strecha_dir() -> Path:
    return shared_path("data", "strecha")


@pytest.fixture(scope="module")
def single_thread():
    """Run a module's tiny-tensor tests on one torch thread (threads only add contention), then restore."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


FOUNTAIN_PAIR = ("0004.jpg", "0006.jpg")
"""The fountain-P11 pair of the AdaLAM tests (tests/test_adalam.py and experiments/tests/test_adalam_eval.py)."""


@pytest.fixture(scope="module")
def fountain(single_thread):
    """Features (features.h5 layout, as tensors with a batch axis) and GT cameras of fountain-P11's FOUNTAIN_PAIR."""
    import numpy as np
    import torch
    from loc_pipeline import extract, match
    from loc_pipeline.datasets import strecha
    scene = shared_path("data", "strecha", "fountain-P11")
    feats = [extract.extract_image(scene / "images" / name, dict(extract.DEFAULT_CONF)) for name in FOUNTAIN_PAIR]
    cams = [strecha.read_camera_file(scene / "gt_dense_cameras" / f"{name}.camera", tuple(f["image_size"]))
            for name, f in zip(FOUNTAIN_PAIR, feats)]
    tensors = [{k: torch.from_numpy(np.asarray(v, np.float32))[None] for k, v in f.items()} for f in feats]
    return {"scene": scene, "feats": feats, "cams": cams, "data": match.pair_inputs(*tensors)}


@pytest.fixture(scope="module")
def small_town(tmp_path_factory) -> Path:
    """The embedded town with 12 database images and 3 day + 3 night queries at 640x480 (seconds to render)."""
    from loc_pipeline.datasets import synthetic
    root = tmp_path_factory.mktemp("scene") / "synthetic"
    synthetic.generate(root, seed=0, num_db=12, num_day=3, num_night=3, width=640, height=480)
    return root
