"""Shared fixtures: the ../shared data beside the project (skipped with a message where absent)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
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


@pytest.fixture(scope="session")
def small_town(tmp_path_factory) -> Path:
    """The embedded town with 12 database images and 3 day + 3 night queries at 640x480 (seconds to render),
    rendered once for the session: read-only (a test that alters it works on a copy)."""
    from loc_pipeline.datasets import synthetic
    root = tmp_path_factory.mktemp("scene") / "synthetic"
    synthetic.generate(root, seed=0, num_db=12, num_day=3, num_night=3, width=640, height=480)
    return root


TOWN_ARGS = ["--dataset", "synthetic", "--set", "extract.max_keypoints=1024"]
"""The options of the runs on ``small_town`` (the session's ``town_run``, and runs compared with it)."""


def on_one_torch_thread(fn, *args):
    """``fn(*args)`` with torch on one thread, as in a Ray task (the same rounding), then the count restored."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def town_run(small_town, tmp_path_factory) -> Path:
    """The output folder of one NN-ratio localization of ``small_town`` (``TOWN_ARGS``, report included), torch on
    one thread so that test_executor can compare a Ray run with it file for file. Shared by test_cli, test_report,
    test_executor and test_bench instead of each localizing the town again; read-only: a test that reruns or
    rewrites it works on a copy (``copy_run``)."""
    from loc_pipeline import localize
    out = tmp_path_factory.mktemp("town_run")
    assert on_one_torch_thread(localize.main, [*TOWN_ARGS, "--data-dir", str(small_town), "--outputs", str(out)]) == 0
    return out


def covisible_pairs(scene: Path, path: Path, k: int = 3) -> Path:
    """Each query of the synthetic ``scene`` with its (at most) k most covisible database images (scene.json): a
    small retrieval file for ``--pairs-loc``."""
    import json
    info = json.loads((scene / "scene.json").read_text())
    path.write_text("".join(f"{q} {db}\n" for q, v in sorted(info["query_overlap"].items())
                            for db, _ in v["covisible"][:k]))
    return path


@pytest.fixture(scope="session")
def town_lecot_run(small_town, town_run, tmp_path_factory) -> Path:
    """``town_run`` with ``--matcher lecot`` (the bundled weights), its features reused (copied), report included, on
    fewer pairs than the exhaustive ones (each image with its 4 nearest database cameras, each query with its 3 most
    covisible database images: a pruner costs per pair); read-only, shared by test_cli and test_report."""
    from loc_pipeline import localize
    out = tmp_path_factory.mktemp("town_lecot_run")
    for h5 in town_run.glob("feats-*.h5"):
        shutil.copy(h5, out / h5.name)
    pairs_loc = covisible_pairs(small_town, tmp_path_factory.mktemp("town_lecot_pairs") / "pairs-loc.txt")
    assert localize.main([*TOWN_ARGS, "--data-dir", str(small_town), "--outputs", str(out), "--matcher", "lecot",
                          "--set", "pairs.db.method=poses", "--set", "pairs.db.num_matched=4",
                          "--pairs-loc", str(pairs_loc)]) == 0
    return out


def copy_run(run: Path, dest: Path, *ignore: str) -> Path:
    """A copy of run folder ``run`` at ``dest`` (its lock file and the ``ignore`` patterns left out), for a test that
    reruns or rewrites a shared run."""
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns(".lock", *ignore))
    return dest


TINY_TOWN_ARGS = ["--set", "extract.max_keypoints=512", "--no-report"]
"""The CLI options of the crash and full-disk runs on ``tiny_town`` (tests/test_reliability.py, test_disk_full.py)."""


def tiny_town_cli(scene: Path, out: Path, env: dict | None = None, timeout: int = 900, **kwargs):
    """``python -m loc_pipeline.localize`` on ``scene`` into ``out`` with ``TINY_TOWN_ARGS`` in a subprocess, h5
    items flushed every 4 (``LOC_PIPELINE_FLUSH_ITEMS``) and ``env`` added; ``kwargs`` go to subprocess.run."""
    cmd = [sys.executable, "-m", "loc_pipeline.localize", "--data-dir", str(scene), "--outputs", str(out),
           *TINY_TOWN_ARGS]
    return subprocess.run(cmd, env={**os.environ, "LOC_PIPELINE_FLUSH_ITEMS": "4", **(env or {})}, timeout=timeout,
                          **kwargs)


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory) -> Path:
    """A smaller town (9 database images, 2 day + 2 night queries at 640x480) for the subprocess runs of the crash
    and full-disk tests, rendered once for the session; read-only."""
    from loc_pipeline.datasets import synthetic
    root = tmp_path_factory.mktemp("tiny_town") / "synthetic"
    synthetic.generate(root, seed=0, num_db=9, num_day=2, num_night=2, width=640, height=480)
    return root


@pytest.fixture(scope="session")
def tiny_town_clean_run(tiny_town, tmp_path_factory) -> Path:
    """The output folder of one uninterrupted ``tiny_town_cli`` run: the reference the crash and full-disk tests
    compare their resumed runs with; read-only."""
    out = tmp_path_factory.mktemp("tiny_town_clean") / "clean"
    done = tiny_town_cli(tiny_town, out, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return out
