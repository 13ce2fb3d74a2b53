"""The notebooks run headless end to end on small settings, with no cell error and no blank figure.

Each notebook is executed with nbclient in the repository root, parameters passed as environment variables
(the notebooks read ``NB_*``). They run on the session's small town (conftest.small_town) and its NN-ratio and
LeCoT runs (conftest.town_run, town_lecot_run); make test-full also runs 01 and 02 on the default town of
``make demo``, rendered once for the module under a temporary folder, 02 localizing it.
"""
from __future__ import annotations

import base64
import io
import time
import zlib  # noqa: F401  (before pycolmap: see loc_pipeline.viz.zlib_works)
from pathlib import Path

import numpy as np
import pytest

from conftest import covisible_pairs

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
Image = pytest.importorskip("PIL.Image")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
TIMINGS: dict[str, float] = {}


@pytest.fixture(scope="module")
def default_town(tmp_path_factory) -> Path:
    """The town of ``make demo`` (36 database images, 10 + 10 queries at 800x600)."""
    from loc_pipeline.datasets import synthetic
    return synthetic.generate(tmp_path_factory.mktemp("scene") / "synthetic", seed=0)


@pytest.fixture(params=["small-town", pytest.param("default-town", marks=pytest.mark.slow)])
def scene(request) -> Path:
    """The session's small town and, in make test-full, the default town."""
    return request.getfixturevalue(request.param.replace("-", "_"))


def execute(name: str, env: dict[str, str], monkeypatch, timeout: int = 300):
    """Run notebooks/<name> in the repo root with ``env``; returns the executed notebook."""
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("TQDM_DISABLE", "1")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    book = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(book, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": str(ROOT)}})
    start = time.perf_counter()
    client.execute()
    TIMINGS[name] = time.perf_counter() - start
    print(f"{name}: {TIMINGS[name]:.1f} s")
    return book


def images(book) -> list[np.ndarray]:
    out = []
    for cell in book.cells:
        for output in cell.get("outputs", []):
            data = output.get("data", {})
            if "image/png" in data:
                out.append(np.asarray(Image.open(io.BytesIO(base64.b64decode(data["image/png"]))).convert("L"),
                                      np.float64))
    return out


def check_images(book, minimum: int) -> None:
    imgs = images(book)
    assert len(imgs) >= minimum, f"expected at least {minimum} figures, got {len(imgs)}"
    for i, img in enumerate(imgs):
        assert img.shape[0] > 100 and img.shape[1] > 100, f"figure {i} is tiny: {img.shape}"
        assert img.var() > 50, f"figure {i} looks blank (pixel variance {img.var():.1f})"


def stream_text(book) -> str:
    return "".join(o.get("text", "") for c in book.cells for o in c.get("outputs", [])
                   if o.get("output_type") == "stream")


def test_notebooks_are_stored_without_outputs():
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        book = nbformat.read(path, as_version=4)
        nbformat.validate(book)
        for cell in book.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, f"{path.name} has stored outputs"


def test_01_matches(scene, tmp_path, monkeypatch):
    book = execute("01_matches.ipynb", {"NB_DATA_DIR": str(scene), "NB_MAX_KEYPOINTS": "1024",
                                        "NB_WORK_DIR": str(tmp_path / "work")}, monkeypatch)
    check_images(book, 1 + 1 + 4 + 1 + 3 + 1)
    from matchers.pruner import WEIGHTS_DIR
    if not (WEIGHTS_DIR / "lecot.pth").exists():
        assert "UNTRAINED" in stream_text(book)


def test_02_localization_of_runs_given(small_town, town_run, town_lecot_run, monkeypatch):
    """``NB_RUNS``: the figures of runs made before (the session's NN-ratio and LeCoT runs of the small town)."""
    book = execute("02_localization.ipynb", {"NB_DATA_DIR": str(small_town), "NB_RUNS": f"{town_run},{town_lecot_run}",
                                             "NB_WORST": "4"}, monkeypatch)
    check_images(book, 1 + 1 + 2)
    assert "localizing the embedded scene" not in stream_text(book)


@pytest.mark.slow
def test_02_localization(default_town, tmp_path, monkeypatch):
    """No ``NB_RUNS``: the notebook localizes the scene with two matchers first."""
    scene = default_town
    pairs_loc = covisible_pairs(scene, tmp_path / "pairs-loc.txt", k=4)
    args = (f"--set extract.max_keypoints=1024 --set pairs.db.method=poses --set pairs.db.num_matched=5 "
            f"--pairs-loc {pairs_loc}")
    book = execute("02_localization.ipynb", {"NB_DATA_DIR": str(scene), "NB_OUTPUTS": str(tmp_path / "runs"),
                                             "NB_MATCHERS": "nearest_neighbor,cne", "NB_LOCALIZE_ARGS": args,
                                             "NB_WORST": "4"}, monkeypatch)
    check_images(book, 1 + 1 + 2)
    for matcher in ("nearest_neighbor", "cne"):
        assert (tmp_path / "runs" / matcher / "manifest.json").exists()


def test_03_training(tmp_path, monkeypatch):
    """A tiny training run (4 iterations, validated at each) and the evaluation on 2 pairs: each pruner costs about
    a second a pair."""
    book = execute("03_training.ipynb", {"NB_TINY_ITERS": "4", "NB_EVAL_PAIRS": "2",
                                         "NB_WORK_DIR": str(tmp_path / "work")}, monkeypatch)
    check_images(book, 2)
    assert (tmp_path / "work" / "tiny" / "lecot-paper" / "log.csv").exists()
