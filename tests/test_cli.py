"""The main job end to end on a small embedded scene, resuming, and bad input refused by name."""
import json
import shutil

import pytest

from loc_pipeline import localize

FAST = ["--set", "extract.max_keypoints=1024"]


@pytest.fixture(scope="module")
def scene(small_town):
    return small_town


@pytest.fixture(scope="module")
def nn_run(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert localize.main(["--dataset", "synthetic", "--data-dir", str(scene), "--outputs", str(out), *FAST]) == 0
    return out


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


def test_rerun_resumes_with_identical_results(nn_run, scene, capsys):
    before = (nn_run / "results.txt").read_text()
    assert localize.main(["--dataset", "synthetic", "--data-dir", str(scene), "--outputs", str(nn_run), *FAST]) == 0
    assert (nn_run / "results.txt").read_text() == before
    manifest = json.loads((nn_run / "manifest.json").read_text())
    assert manifest["timings_s"]["synthetic/extract"] < 5


def test_lecot_runs_end_to_end(scene, tmp_path):
    from matchers.pruner import WEIGHTS_DIR
    weights = "bundled" if (WEIGHTS_DIR / "lecot.pth").exists() else "random"
    code = localize.main(["--dataset", "synthetic", "--data-dir", str(scene), "--outputs", str(tmp_path),
                          "--matcher", "lecot", "--set", f"matcher.weights={weights}", *FAST])
    assert code == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["config"]["matcher"]["name"] == "lecot"
    assert (tmp_path / "results.txt").exists()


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


def test_empty_pairs_and_absent_images(scene, tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path / "a"), "--pairs-db", str(empty), *FAST)
    assert code == 2 and "empty.txt" in err
    absent = tmp_path / "absent.txt"
    absent.write_text("db/db_0000.jpg db/not_there.jpg\n")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path / "b"), "--pairs-db", str(absent), *FAST)
    assert code == 2 and "not_there.jpg" in err and "absent.txt" in err


def test_query_missing_from_pairs(scene, tmp_path, capsys):
    pairs = tmp_path / "loc.txt"
    pairs.write_text("query/day/day_0000.jpg db/db_0000.jpg\n")
    code, err = run_err(capsys, "--data-dir", str(scene), "--outputs", str(tmp_path / "c"), "--pairs-loc", str(pairs), *FAST)
    assert code == 2 and "loc.txt" in err and "no pairs" in err


def test_matcher_presets_on_the_command_line(tmp_path, capsys):
    code, err = run_err(capsys, "--outputs", str(tmp_path), "--matcher", "lowe")
    assert code == 2 and "unknown matcher preset 'lowe'" in err and "NN-mutual" in err and "lecot-paper" in err
    text = " ".join(localize.build_parser().format_help().split())
    assert "'nearest_neighbor' is NN-ratio" in text and "NN-mutual" in text and "cne-paper" in text
    from loc_pipeline import reconstruct
    assert "lecot-paper" in " ".join(reconstruct.build_parser().format_help().split())
