"""The main job end to end on a small embedded scene, resuming, and bad input refused by name."""
import hashlib
import json
import os
import shutil
import subprocess
import sys

import h5py
import pytest

from loc_pipeline import localize, reconstruct
from loc_pipeline.formats.io import FormatError

from conftest import TOWN_ARGS, copy_run

FAST = ["--set", "extract.max_keypoints=1024", "--no-report"]


@pytest.fixture(scope="module")
def scene(small_town):
    return small_town


@pytest.fixture(scope="module")
def nn_run(town_run):
    """The session's NN-ratio run of the town (conftest.town_run, also read by test_report and test_executor)."""
    return town_run


def test_end_to_end_writes_results_manifest_and_accuracy(nn_run, capsys):
    manifest = json.loads((nn_run / "manifest.json").read_text())
    for key in ("features", "pairs_db", "matches_db", "pairs_loc", "matches_loc", "sfm", "results"):
        assert (nn_run / manifest[key].split("/")[-1]).exists() or manifest[key].startswith(str(nn_run)), key
    assert manifest["config"]["matcher"]["name"] == "nearest_neighbor"
    summary = manifest["evaluation"]["summary"]["synthetic"]
    assert set(summary) == {"day", "night", "all"}
    assert summary["day"]["num_queries"] == 3
    assert summary["day"]["recall"][1] >= 66.0, summary
    lines = (nn_run / "results.txt").read_text().splitlines()
    assert all(len(line.split()) == 8 for line in lines)
    assert len(lines) == summary["all"]["num_localized"]


def test_rerun_resumes_with_identical_results(nn_run, scene, tmp_path, capsys):
    run = copy_run(nn_run, tmp_path / "run")  # the shared run stays as it was
    before = (run / "results.txt").read_text()
    assert localize.main([*TOWN_ARGS, "--data-dir", str(scene), "--outputs", str(run), "--no-report"]) == 0
    assert (run / "results.txt").read_text() == before
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["timings_s"]["synthetic/extract"] < 5


def test_lecot_runs_end_to_end_with_the_bundled_weights(town_lecot_run):
    """The session's ``--matcher lecot`` run of the town (conftest.town_lecot_run, also checked by test_report)."""
    from matchers.pruner import bundled_weights
    weights = bundled_weights("lecot", "wide")
    assert weights.exists(), f"{weights}: the bundled LeCoT weights belong to the repository"
    run = town_lecot_run
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["config"]["matcher"]["name"] == "lecot"
    assert manifest["config"]["matcher"]["weights"] == "bundled"
    with h5py.File(manifest["matches_loc"], "r") as f:
        made_by = json.loads(f.attrs["config"])["matcher"]
    assert made_by["weights_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
    assert (run / "results.txt").read_text().strip()


def test_lecot_without_weights_is_refused_before_any_stage(scene, tmp_path, capsys, monkeypatch):
    import matchers.pruner
    monkeypatch.setattr(matchers.pruner, "WEIGHTS_DIR", tmp_path / "no-weights")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path / "a"), "--matcher", "lecot",
                        *FAST)
    assert code == 2 and "--set matcher.weights" in err and str(tmp_path / "no-weights" / "lecot.pth") in err, err
    assert "matcher.weights=random" in err, "the message says how to run untrained on purpose"
    assert not list((tmp_path / "a").glob("feats-*")), "refused before extracting anything"
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path / "b"), "--matcher", "lecot",
                        "--set", f"matcher.weights={tmp_path / 'model_best.pth'}", *FAST)
    assert code == 2 and "--set matcher.weights" in err and "model_best.pth" in err, err


def run_err(capsys, *args):
    code = localize.main(list(args))
    return code, capsys.readouterr().err


def test_unknown_config_key(scene, tmp_path, capsys):
    code, err = run_err(capsys, "--dataset", "synthetic", "--data-dir", str(scene), "--outputs", str(tmp_path),
                        "--set", "matcher.ratio=0.8")
    assert code == 2 and "matcher" in err and "ratio" in err and "valid keys" in err


def test_wrong_type_and_cuda_without_gpu(scene, tmp_path, capsys):
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path), "--set", "extract.max_keypoints=many")
    assert code == 2 and "extract.max_keypoints" in err
    import torch
    if not torch.cuda.is_available():
        code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path), "--set", "device=cuda")
        assert code == 2 and "cuda" in err


def test_missing_dataset_path(tmp_path, capsys):
    code, err = run_err(capsys, "--dataset", "strecha", "--data-dir", str(tmp_path / "nowhere"),
                        "--outputs", str(tmp_path / "o"))
    assert code == 2 and "nowhere" in err


def test_corrupt_image_named_and_features_kept(scene, tmp_path, capsys):
    broken = tmp_path / "synthetic"
    shutil.copytree(scene, broken)
    victim = broken / "images_upright" / "db" / "db_0005.jpg"
    victim.write_bytes(victim.read_bytes()[:200])
    out = tmp_path / "out"
    code, err = run_err(capsys, "--data-dir", str(broken), "--outputs", str(out), *FAST)
    assert code == 2 and "db_0005.jpg" in err
    parts = list(out.glob("*.h5.parts/part-*.h5"))
    assert parts, "features extracted before the error must be kept"
    code = localize.main(["--data-dir", str(broken), "--outputs", str(out), "--skip-unreadable", *FAST])
    assert code == 0


def started_from(run, out, *patterns):
    """``out`` holding the files of the shared run ``run`` that match ``patterns``: the stages before a test's error
    resume from them instead of running again."""
    out.mkdir()
    for pattern in patterns:
        for path in run.glob(pattern):
            shutil.copy(path, out / path.name)
    return out


def test_empty_pairs_and_absent_images(scene, nn_run, tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    a, b = (started_from(nn_run, tmp_path / name, "feats-*.h5") for name in "ab")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(a), "--pairs-db", str(empty), *FAST)
    assert code == 2 and "empty.txt" in err
    absent = tmp_path / "absent.txt"
    absent.write_text("db/db_0000.jpg db/not_there.jpg\n")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(b), "--pairs-db", str(absent), *FAST)
    assert code == 2 and "not_there.jpg" in err and "absent.txt" in err


def test_query_missing_from_pairs(scene, nn_run, tmp_path, capsys):
    pairs = tmp_path / "loc.txt"
    pairs.write_text("query/day/day_0000.jpg db/db_0000.jpg\n")
    c = started_from(nn_run, tmp_path / "c", "feats-*.h5", "pairs-db.txt", "matches-db-*.h5")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(c), "--pairs-loc", str(pairs), *FAST)
    assert code == 2 and "loc.txt" in err and "no pairs" in err


def test_matcher_presets_on_the_command_line(tmp_path, capsys):
    code, err = run_err(capsys, "--outputs", str(tmp_path), "--matcher", "lowe")
    assert code == 2 and "unknown matcher 'lowe'" in err and "NN-mutual" in err and "lecot-paper" in err
    text = " ".join(localize.build_parser().format_help().split())
    assert "'nearest_neighbor' alone is hloc's mutual check" in text and "NN-mutual" in text and "cne-paper" in text
    from loc_pipeline import reconstruct
    assert "lecot-paper" in " ".join(reconstruct.build_parser().format_help().split())


BUG = """
import sys
from loc_pipeline import extract, localize
def bug(*args, **kwargs):
    raise KeyError("descriptors")
extract.main = bug
sys.exit(localize.main(sys.argv[1:]))
"""


def test_a_bug_in_a_stage_ends_with_its_traceback_not_exit_2(scene, tmp_path):
    """Only the project's error classes (matchers.base.UserError) become 'error:' + exit 2; a KeyError is a bug."""
    done = subprocess.run([sys.executable, "-c", BUG, "--data-dir", str(scene), "--outputs", str(tmp_path), *FAST],
                          capture_output=True, text=True, timeout=600, env=os.environ)
    assert done.returncode not in (0, 2), done.stderr[-2000:]
    assert "Traceback" in done.stderr and "KeyError: 'descriptors'" in done.stderr
    assert "error: descriptors" not in done.stderr


def test_a_user_error_in_a_stage_is_one_line_and_exit_2(scene, tmp_path, capsys, monkeypatch):
    def bad_file(*args, **kwargs):
        raise FormatError("features.h5: not a features file")

    monkeypatch.setattr(localize.extract, "main", bad_file)
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path), *FAST)
    assert code == 2 and err.strip() == "error: features.h5: not a features file"


def test_reconstruct_cli_reports_user_errors_and_keeps_bugs(tmp_path, capsys, monkeypatch):
    args = ["--images", str(tmp_path), "--outputs", str(tmp_path / "out")]
    monkeypatch.setattr(reconstruct, "run", lambda *a, **k: (_ for _ in ()).throw(
        reconstruct.ReconstructionError("3 of 9 images registered")))
    assert reconstruct.main(args) == 2
    assert capsys.readouterr().err.strip() == "error: 3 of 9 images registered"
    assert reconstruct.main([*args, "--camera", "SIMPLE_RADIAL:a,b"]) == 2
    assert "--camera" in capsys.readouterr().err
    monkeypatch.setattr(reconstruct, "run", lambda *a, **k: {}["stats"])
    with pytest.raises(KeyError, match="stats"):
        reconstruct.main(args)
