"""Map adaptation (loc_pipeline.adapt): bad values refused by name, a map too small reported and run unadapted, the
fine-tune never given a query image, and a rerun that reuses what the first run wrote."""
from __future__ import annotations

import filecmp
import json
from pathlib import Path

import h5py
import pytest

from conftest import TOWN_ARGS, copy_run, covisible_pairs
from loc_pipeline import adapt, config as config_mod, localize
from loc_pipeline.formats.io import list_h5_names

QUICK = ["adapt.max_iterations=2", "adapt.val_every=1", "adapt.batch=2", "adapt.num_corr=256", "adapt.val_draws=1",
         "adapt.max_val_pairs=4", "adapt.min_train_pairs=2", "adapt.min_val_pairs=1", "adapt.min_covisible=20"]
"""An adaptation of seconds: two iterations on a map of the small town."""


@pytest.mark.parametrize("key, value, words", [
    ("holdout", 1.5, "strictly between 0 and 1"), ("minutes", -1, ">= 0"), ("batch", 0, ">= 1"),
    ("night_fraction", 2, "[0, 1]"), ("max_iterations", 0.5, "whole number"), ("control", 3, "training dump"),
])
def test_bad_adapt_values_are_refused_by_name(key, value, words):
    pattern = rf"adapt\.{key}.*{words}" if words[0] != "[" else rf"adapt\.{key}"
    with pytest.raises(config_mod.ConfigError, match=pattern):
        config_mod.load(None, [f"adapt.{key}={value}"])


def test_adapting_a_matcher_without_weights_is_refused(capsys, tmp_path):
    assert localize.main(["--outputs", str(tmp_path / "o"), "--adapt", "1"]) == 2
    assert "'nearest_neighbor' has no weights to adapt" in capsys.readouterr().err
    assert localize.main(["--outputs", str(tmp_path / "o"), "--matcher", "oanet", "--adapt", "1",
                          "--set", "matcher.weights=random"]) == 2
    assert "'random'" in capsys.readouterr().err


def _sfm(run: Path) -> Path:
    return Path(json.loads((run / "manifest.json").read_text())["sfm"])


def _rerun(run: Path, small_town: Path, tmp_path: Path, sets: list[str]) -> dict:
    pairs_loc = covisible_pairs(small_town, tmp_path / "pairs-loc.txt")
    argv = [*TOWN_ARGS, "--data-dir", str(small_town), "--outputs", str(run), "--matcher", "lecot", "--no-report",
            "--set", "pairs.db.method=poses", "--set", "pairs.db.num_matched=4", "--pairs-loc", str(pairs_loc),
            "--adapt", "1", *[x for s in sets for x in ("--set", s)]]
    assert localize.main(argv) == 0
    return json.loads((run / "manifest.json").read_text())


def test_adapted_run_never_sees_a_query_and_resumes_identically(town_lecot_run, small_town, tmp_path):
    run = copy_run(town_lecot_run, tmp_path / "run", "report*", "matches-loc-*", "results.txt*")
    first = _rerun(run, small_town, tmp_path, QUICK)
    info = first["adapt"]
    assert info["iterations"] == 2 and info["kept"] in ("adapted", "original")
    assert set(info["scores"]) >= {"original", "adapted"} and info["pairs"]["train"] >= 2
    report = json.loads(Path(info["report"]).read_text())
    workdir = Path(info["report"]).parent
    queries = {line.split()[0] for line in Path(first["queries"]).read_text().splitlines()}
    db = {n for n in list_h5_names(Path(first["features"])) if n not in queries}
    seen = set(list_h5_names(Path(report["map_dir"]) / "features.h5"))
    assert seen and not seen & queries
    assert {n.split("/", 1)[1] if n.startswith("night-") else n for n in seen} <= db
    assert set(report["held_out_images"]) <= db
    listed = [line.split() for line in Path(report["pairs_file"]).read_text().splitlines()]
    assert listed and {n for a, b, _ in listed for n in (a, b)} <= db
    assert all((a in report["held_out_images"] or b in report["held_out_images"]) == (part == "val")
               for a, b, part in listed)
    matches = Path(first["matches_loc"])
    expected_tag = report["matcher"].get("weights") == str(workdir / "lecot_adapted.pth")
    assert expected_tag == (report["kept"] == "adapted")
    stamp = {p.name: p.stat().st_mtime_ns for p in workdir.rglob("*") if p.is_file()}
    saved = tmp_path / "first"
    saved.mkdir()
    for name in ("results.txt", matches.name):
        (saved / name).write_bytes((run / name).read_bytes())
    second = _rerun(run, small_town, tmp_path, QUICK)
    assert second["adapt"] == info and second["matches_loc"] == first["matches_loc"]
    assert {p.name: p.stat().st_mtime_ns for p in workdir.rglob("*") if p.is_file()} == stamp
    for name in ("results.txt", matches.name):
        assert filecmp.cmp(saved / name, run / name, shallow=False)


def test_a_map_too_small_is_reported_by_name_and_runs_unadapted(town_lecot_run, small_town, tmp_path):
    run = copy_run(town_lecot_run, tmp_path / "run", "report*", "results.txt*")
    manifest = _rerun(run, small_town, tmp_path, [*QUICK, "adapt.min_train_pairs=100000"])
    assert "adapt.min_train_pairs=100000" in manifest["adapt"]["skipped"]
    unadapted = json.loads((town_lecot_run / "manifest.json").read_text())
    assert Path(manifest["matches_loc"]).name == Path(unadapted["matches_loc"]).name


def test_standalone_adapt_writes_the_chosen_weights(town_lecot_run, small_town, tmp_path, capsys):
    features = next(town_lecot_run.glob("feats-*.h5"))
    out = tmp_path / "lecot_town.pth"
    argv = ["--reference", str(_sfm(town_lecot_run)), "--images",
            json.loads((town_lecot_run / "manifest.json").read_text())["image_dir"],
            "--features", str(features), "--matcher", "lecot", "--minutes", "1", "--out", str(out),
            "--set", "extract.max_keypoints=1024",
            *[x for s in QUICK for x in ("--set", s)]]
    assert adapt.main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.exists() and printed["kept"] in ("adapted", "original") and printed["iterations"] == 2
    report = tmp_path / "lecot_town-adapt" / "adapt.json"
    first_dir = json.loads(report.read_text())["map_dir"]
    assert adapt.main([*argv, "--set", "adapt.holdout=0.5"]) == 0  # another split: new dumps, none reused
    assert json.loads(report.read_text())["map_dir"] != first_dir and Path(first_dir).is_dir()
    capsys.readouterr()
    with h5py.File(features, "r"):
        pass  # the run's features file is left readable and unchanged in name
    assert not any(n.startswith("night-") for n in list_h5_names(features))
    small = ["--set", "adapt.min_val_pairs=100000"]
    assert adapt.main([*argv[:-2 * len(QUICK)], "--out", str(tmp_path / "x.pth"), "--workdir", str(tmp_path / "w"),
                       *[x for s in QUICK for x in ("--set", s)], *small]) == 2
    assert "adapt.min_val_pairs=100000" in capsys.readouterr().err
    assert adapt.main([*argv, "--control", str(tmp_path / "missing.h5")]) == 2
    assert "config key 'adapt.control': no such dump" in capsys.readouterr().err


@pytest.mark.parametrize("network", ["oanet", "cne"])
def test_standalone_adapt_fine_tunes_oanet_and_cne(town_lecot_run, tmp_path, capsys, network):
    """The other two pruners adapt as LeCoT does: their wide candidates and side cues, two iterations, a report."""
    out = tmp_path / f"{network}_town.pth"
    argv = ["--reference", str(_sfm(town_lecot_run)), "--images",
            json.loads((town_lecot_run / "manifest.json").read_text())["image_dir"],
            "--features", str(next(town_lecot_run.glob("feats-*.h5"))), "--matcher", network, "--minutes", "1",
            "--out", str(out), "--set", "extract.max_keypoints=1024", *[x for s in QUICK for x in ("--set", s)]]
    assert adapt.main(argv) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.exists() and printed["iterations"] == 2
    report = json.loads((tmp_path / f"{network}_town-adapt" / "adapt.json").read_text())
    assert report["preset"] == network and report["matcher"]["name"] == network
