"""Training stack: data format, losses falling, exact resume, the mAP protocol, bundled weights vs NN + RANSAC."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from matchers.training import data as tdata
from loc_pipeline import config, dump as tdump
from matchers.nets.geometry import episym_np, essential_np
from matchers.protocol import RATIO_THRESHOLD
from matchers.training import metrics
from matchers.training.train import check_resume_args, parse_args, train

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
WEIGHTS = Path(__file__).resolve().parents[1] / "matchers" / "weights"


@pytest.fixture(scope="module")
def tiny_dump(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("dump") / "tiny.h5"
    pairs = tdump.geometric_pairs(8, np.random.default_rng(3), n_corr=256)
    tdata.write_pairs(path, pairs)
    return path


def _train(model, dump, out, iters, extra=()):
    """A short run of ``train``: a network's name trains its ``-paper`` preset (every 1-NN match of the geometric
    dump, no side cues), a preset's name that preset."""
    preset = model if "-" in model else f"{model}-paper"
    args = parse_args(["--model", preset, "--train", str(dump), "--iters", str(iters), "--batch", "4",
                       "--num-corr", "64", "--out", str(out), "--threads", "1", "--seed", "1", "--log-every", "1",
                       "--val-every", "1000", "--save-every", "1000", "--geo-warmup", "5", "--no-progress", *extra])
    return train(args)


def test_oanet_format_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    pairs = tdump.geometric_pairs(3, rng, n_corr=100)
    path = tmp_path / "pairs.h5"
    assert tdata.write_pairs(path, pairs) == 3
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == sorted(tdata.KEYS + ("ratios1",))
        assert sorted(f["xs"].keys()) == ["0", "1", "2"]
        assert f["xs"]["1"].shape == (1, 100, 4) and f["xs"]["1"].dtype == np.float32
        assert f["ys"]["0"].shape == (100, 1) and f["Rs"]["0"].shape == (3, 3) and f["ts"]["0"].shape == (3, 1)
        assert f["f1s"]["2"].shape == (1, 2) and f["cx1s"]["0"].shape == (1,)
    back = tdata.read_pairs(path)
    for a, b in zip(pairs, back):
        for key in tdata.KEYS + ("ratios1",):
            np.testing.assert_allclose(np.asarray(a[key], np.float32).reshape(-1), b[key].reshape(-1), rtol=1e-6)
    item = tdata.CorrespondenceDataset(path)[0]
    E = essential_np(item["R"], item["t"])
    assert episym_np(item["virt"][:, :2], item["virt"][:, 2:], E).max() < 1e-8
    batch = tdata.collate([tdata.CorrespondenceDataset(path)[i] for i in range(3)], 50, np.random.default_rng(0))
    assert batch["xs"].shape == (3, 1, 50, 4) and batch["virt"].shape == (3, 400, 4)
    rows = batch["xs"][0, 0].numpy()
    assert len(np.unique(rows, axis=0)) == 50


def test_training_loss_falls(tiny_dump, tmp_path):
    _train("cne", tiny_dump, tmp_path, 20, ["--geo-warmup", "100000"])
    with open(tmp_path / "log.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f) if r["loss"]]
    assert len(losses) == 20
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    ck = torch.load(tmp_path / "checkpoint.pth", weights_only=False)
    assert {"epoch", "state_dict", "best_acc", "optimizer", "scheduler", "rng", "iteration"} <= set(ck)


@pytest.mark.parametrize("model", ["cne", "lecot"])
def test_exact_resume(tiny_dump, tmp_path, model):
    _train(model, tiny_dump, tmp_path / "full", 20)
    _train(model, tiny_dump, tmp_path / "split", 20, ["--stop-at", "10"])
    assert torch.load(tmp_path / "split" / "checkpoint.pth", weights_only=False)["iteration"] == 10
    _train(model, tiny_dump, tmp_path / "split", 20, ["--resume", str(tmp_path / "split" / "checkpoint.pth")])
    a = torch.load(tmp_path / "full" / "checkpoint.pth", weights_only=False)
    b = torch.load(tmp_path / "split" / "checkpoint.pth", weights_only=False)
    assert a["iteration"] == b["iteration"] == 20
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k


def test_resume_refuses_other_model_candidates_or_min_corr(tiny_dump, tmp_path):
    rm = ["--candidates", "ratio-mutual", "--min-corr", "32"]
    _train("cne", tiny_dump, tmp_path, 4, [*rm, "--stop-at", "2"])
    ck = str(tmp_path / "checkpoint.pth")
    with pytest.raises(SystemExit, match="--candidates ratio-mutual, this command gives --candidates nn"):
        _train("cne", tiny_dump, tmp_path, 4, ["--resume", ck, "--min-corr", "32"])
    with pytest.raises(SystemExit, match="--min-corr 32, this command gives --min-corr 16"):
        _train("cne", tiny_dump, tmp_path, 4, ["--resume", ck, "--candidates", "ratio-mutual"])
    with pytest.raises(SystemExit, match="--model cne, this command gives --model oanet"):
        _train("oanet", tiny_dump, tmp_path, 4, ["--resume", ck, *rm])
    assert _train("cne", tiny_dump, tmp_path, 4, ["--resume", ck, *rm])["iterations"] == 4


def test_resume_reads_a_missing_or_default_argument_as_its_default():
    a = parse_args(["--model", "lecot-paper", "--train", "x.h5", "--iters", "1", "--resume", "ck.pth"])
    check_resume_args(a, {}, 64, 64)
    check_resume_args(a, {"model": "lecot", "candidates": "nn", "min_corr": None}, 64, 64)
    with pytest.raises(SystemExit, match="--min-corr 64, this command gives --min-corr 40"):
        check_resume_args(a, {"min_corr": None}, 40, 64)


def test_init_fine_tunes_from_weights(tiny_dump, tmp_path):
    _train("cne", tiny_dump, tmp_path / "base", 5)
    base = tmp_path / "base" / "checkpoint.pth"
    _train("cne", tiny_dump, tmp_path / "ft", 3, ["--init", str(base), "--lr", "0"])
    a = torch.load(base, weights_only=False)
    b = torch.load(tmp_path / "ft" / "checkpoint.pth", weights_only=False)
    assert b["iteration"] == 3
    learned = [k for k in a["state_dict"] if "running_" not in k and "num_batches" not in k]
    assert learned
    for k in learned:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    with pytest.raises(SystemExit, match="not both"):
        _train("cne", tiny_dump, tmp_path / "x", 1, ["--init", str(base), "--resume", str(base)])
    with pytest.raises(SystemExit, match="no such file"):
        _train("cne", tiny_dump, tmp_path / "x", 1, ["--init", str(tmp_path / "missing.pth")])


def test_overlapping_pairs_uses_either_direction():
    views = [tdump.View(n, np.eye(3), np.eye(3), np.zeros(3)) for n in ("a", "b", "q")]
    overlap = {"a": {"b": 0.5}, "q": {"a": 0.35, "b": 0.1}}
    assert tdump.overlapping_pairs(views, overlap, 0.3) == [(0, 1), (0, 2), (1, 0), (2, 0)]
    assert tdump.overlapping_pairs(views, overlap, 0.05) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]


def test_cuda_without_gpu_is_a_clear_error(tiny_dump, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(SystemExit, match="no CUDA GPU"):
        _train("cne", tiny_dump, tmp_path, 1, ["--device", "cuda"])


def test_map_against_hand_made_errors():
    deg = np.radians
    err_q = deg(np.array([1, 4, 6, 3, 16, 22, 50, 180.0]))
    err_t = deg(np.array([2, 1, 2, 11, 0, 1, 3, 90.0]))
    m = metrics.pose_map(err_q, err_t)
    assert m["mAP5"] == pytest.approx(2 / 8)
    assert m["mAP10"] == pytest.approx((2 / 8 + 3 / 8) / 2)
    assert m["mAP20"] == pytest.approx((2 + 3 + 4 + 5) / 8 / 4)
    assert m["mAP30"] == pytest.approx((2 + 3 + 4 + 5 + 6 + 6) / 8 / 6)


def test_pose_errors_and_failures():
    import cv2

    R = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(10)]))[0]
    eq, et = metrics.evaluate_R_t(np.eye(3), [1, 0, 0], R, [-np.cos(0.2), np.sin(0.2), 0])
    assert np.degrees(eq) == pytest.approx(10, abs=1e-4)
    assert et == pytest.approx(0.2, abs=1e-6)
    pts = np.zeros((3, 2))
    assert metrics.eval_decompose(pts, pts, np.eye(3), [1, 0, 0]) == metrics.FAIL
    degenerate = np.zeros((50, 2))
    eq, et = metrics.eval_decompose(degenerate, degenerate, np.eye(3), [1, 0, 0])
    assert np.isfinite(eq) and np.isfinite(et)
    assert metrics.eval_nondecompose(pts, pts, np.full((3, 3), np.nan), np.eye(3), [1, 0, 0], np.ones(3)) == metrics.FAIL


def test_bundled_model_beats_nn_ransac(tmp_path):
    """The papers' protocol (every 1-NN match, the -paper presets' files) on real pairs of castle-P19, at 2048
    keypoints (LeCoT's attention over every 1-NN match of 4096 costs 2 s a pair)."""
    castle = SHARED / "data" / "strecha" / "castle-P19"
    if not castle.is_dir():
        pytest.skip(f"real data not found at {castle} (the shared data folder is absent on this machine)")
    from matchers.pruner import bundled_weights
    bundled = [m for m in ("lecot", "oanet", "cne") if bundled_weights(m, "nn").exists()]
    if not bundled:
        pytest.skip(f"no bundled weights for every 1-NN match in {WEIGHTS}")
    import cv2
    from matchers.training.evaluate import evaluate_baseline, evaluate_model, pruner

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    source = tdump.load_strecha(castle)
    source.views = source.views[:5]
    settings = tdump.Settings(tdump.extract_conf(config.load(overrides=["extract.max_keypoints=2048"])), tmp_path)
    pairs = tdump.dump_source(source, settings, np.random.default_rng(0))
    assert len(pairs) >= 6
    cv2.setRNGSeed(0)
    base = metrics.summarize(evaluate_baseline(pairs))["mAP20_ransac"]
    scores = {}
    for m in bundled:
        cv2.setRNGSeed(0)
        scores[m] = metrics.summarize(evaluate_model(pruner(f"{m}-paper"), m, pairs, candidates="nn"))["mAP20_ransac"]
    torch.set_num_threads(threads)
    assert max(scores.values()) > base, (scores, base)


def test_val_metric_with_ransac_selects_and_logs(tiny_dump, tmp_path):
    args = ["--val", str(tiny_dump), "--val-every", "2", "--val-metric", "mAP5_ransac"]
    summary = _train("cne", tiny_dump, tmp_path, 4, args)
    with open(tmp_path / "log.csv") as f:
        vals = [r for r in csv.DictReader(f) if r["val_mAP5_ransac"]]
    assert len(vals) == 2 and all(0.0 <= float(r["val_mAP5_ransac"]) <= 1.0 for r in vals)
    assert summary["best_acc"] == max(float(r["val_mAP5_ransac"]) for r in vals)


def test_val_draws_select_on_the_mean_over_ransac_draws(tiny_dump, tmp_path):
    args = ["--val", str(tiny_dump), "--val-every", "2", "--val-metric", "mAP5_ransac", "--val-draws", "3"]
    summary = _train("cne", tiny_dump, tmp_path, 2, args)
    with open(tmp_path / "log.csv") as f:
        vals = [float(r["val_mAP5_ransac"]) for r in csv.DictReader(f) if r["val_mAP5_ransac"]]
    from matchers.training.evaluate import load_model
    from matchers.training.train import validate
    net = load_model("cne", tmp_path / "model_best.pth")
    m = validate(net, "cne", tdata.read_pairs(tiny_dump), None, ransac=True, draws=3)
    assert len(vals) == 1 and summary["best_acc"] == pytest.approx(vals[0]) and vals[0] == pytest.approx(m["mAP5_ransac"])
    with pytest.raises(SystemExit):
        parse_args(["--model", "cne-paper", "--train", str(tiny_dump), "--iters", "1", "--val-draws", "3"])
    prosac = tmp_path / "prosac"
    _train("cne", tiny_dump, prosac, 2, [*args[:5], "mAP5_prosac", *args[6:]])
    with open(prosac / "log.csv") as f:
        got = [float(r["val_mAP5_prosac"]) for r in csv.DictReader(f) if r["val_mAP5_prosac"]]
    m = validate(load_model("cne", prosac / "model_best.pth"), "cne", tdata.read_pairs(tiny_dump), None, ransac=True,
                 estimator="prosac", draws=3)
    assert len(got) == 1 and got[0] == pytest.approx(m["mAP5_ransac"])


def test_val_metric_with_prosac_selects_and_logs_its_own_column(tiny_dump, tmp_path):
    args = ["--val", str(tiny_dump), "--val-every", "2", "--val-metric", "mAP5_prosac"]
    summary = _train("cne", tiny_dump, tmp_path, 4, args)
    with open(tmp_path / "log.csv") as f:
        vals = [r for r in csv.DictReader(f) if r["val_mAP5"]]
    assert len(vals) == 2 and not any(r["val_mAP5_ransac"] for r in vals)
    assert all(0.0 <= float(r["val_mAP5_prosac"]) <= 1.0 for r in vals)
    assert summary["best_acc"] == max(float(r["val_mAP5_prosac"]) for r in vals)


@pytest.mark.skipif(not __import__("matchers.training.train", fromlist=["cpu_has_bf16"]).cpu_has_bf16(),
                    reason="this CPU has no bf16 units (AVX512-BF16 / AMX): --amp on CPU is refused there")
def test_cpu_bf16_autocast_trains(tiny_dump, tmp_path):
    summary = _train("lecot", tiny_dump, tmp_path, 3, ["--amp"])
    assert summary["iterations"] == 3
    ck = torch.load(tmp_path / "checkpoint.pth", weights_only=False)
    assert all(v.dtype == torch.float32 for v in ck["state_dict"].values() if v.is_floating_point())


def test_cpu_amp_without_bf16_units_is_refused(tiny_dump, tmp_path, monkeypatch):
    from matchers.training import train as train_mod
    monkeypatch.setattr(train_mod, "cpu_has_bf16", lambda: False)
    with pytest.raises(SystemExit, match="bf16 units"):
        _train("cne", tiny_dump, tmp_path, 1, ["--amp"])


def test_night_like_is_dark_noisy_uneven_and_deterministic():
    from loc_pipeline.datasets.photometric import night_like, night_seed
    rng = np.random.default_rng(0)
    day = np.clip(rng.normal(150, 40, size=(120, 160)), 0, 255).astype(np.uint8)
    night = night_like(day, night_seed("a.jpg", 0))
    assert night.shape == day.shape and night.dtype == np.uint8
    assert night.mean() < 0.5 * day.mean()
    assert np.array_equal(night, night_like(day, night_seed("a.jpg", 0)))
    assert not np.array_equal(night, night_like(day, night_seed("b.jpg", 0)))
    flat = night_like(np.full((120, 160), 200, np.uint8), 7).astype(float)
    quads = [flat[:60, :80].mean(), flat[:60, 80:].mean(), flat[60:, :80].mean(), flat[60:, 80:].mean()]
    assert max(quads) > 1.3 * min(quads), quads  # uneven light
    colour = night_like(np.full((8, 8, 3), 128, np.uint8), 1)
    assert colour.shape == (8, 8, 3)
    with pytest.raises(ValueError, match="uint8"):
        night_like(day.astype(np.float32), 0)


def test_kitti_loader_and_frame_gap_pairs(tmp_path):
    seq = SHARED / "data" / "train" / "kitti-1"
    if not seq.is_dir():
        pytest.skip(f"real data not found at {seq} (the shared data folder is absent on this machine)")
    views = tdump.load_kitti(seq).views
    assert len(views) == 51 and views[0].K[0, 0] == pytest.approx(707.0912)
    assert views[0].name == "image_l/000000.png" and views[0].night_key == "kitti-1/000000.png"
    np.testing.assert_allclose(views[0].R, np.eye(3), atol=1e-9)
    centre = -views[1].R.T @ views[1].t
    np.testing.assert_allclose(centre, [-1.401751e-02, -2.820321e-02, 1.198998], atol=1e-6)  # poses.txt line 2
    pairs = tdump.frame_gap_pairs(views, range(2, 9))
    assert (0, 1) not in pairs and (0, 2) in pairs and (2, 0) in pairs and (0, 9) not in pairs
    source = tdump.Source("kitti-1", seq, views[:12], tdump.frame_gap_pairs(views[:12], range(3, 4)))
    settings = tdump.Settings({**tdump.extract_conf(config.load()), "max_keypoints": 1000}, tmp_path,
                              night_fraction=0.5, night_seed=1)
    recs = tdump.dump_source(source, settings, np.random.default_rng(0))
    assert len(recs) >= 10
    copies = len(list((tmp_path / "kitti-1" / "night-s1" / "image_l").glob("*.png")))
    assert 0 < copies <= settings.summary["kitti-1"]["night"]
    assert np.mean([float((r["ys"] < 1e-4).mean()) for r in recs]) > 0.1


def test_evaluate_lecot_decisions_as_rows(tiny_dump, capsys):
    from matchers.training import evaluate as tev
    if not (WEIGHTS / "lecot_ratio.pth").exists():
        pytest.skip(f"no bundled LeCoT weights in {WEIGHTS}")
    models = ["lecot-paper", "lecot-paper:logit", "lecot-paper:residual_or_logit"]
    assert tev.main(["--model", *models, "--data", str(tiny_dump), "--max-pairs", "3", "--no-baselines",
                     "--threads", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| lecot")]
    assert [r.split("|")[1].strip() for r in rows] == models
    recall = [float(r.split("|")[3]) for r in rows]
    assert recall[2] >= max(recall[0], recall[1]) - 1e-9  # the union keeps at least what either keeps


def test_evaluate_model_spec_sets_the_logit_cut(tiny_dump, capsys):
    from matchers.training import evaluate as tev
    assert tev.parse_model_spec("lecot:logit@1.5") == ("lecot", "logit", 1.5)
    assert tev.parse_model_spec("oanet-paper@-0.5") == ("oanet-paper", None, -0.5)
    assert tev.parse_model_spec("cne") == ("cne", None, None)
    assert tev.pruner("lecot", None, "wide", "logit", 1.0).conf["logit_threshold"] == 1.0
    assert tev.pruner("oanet", None, "wide", cut=2.0).conf["inlier_threshold"] == 2.0
    with pytest.raises(SystemExit):
        tev.main(["--model", "lecot@high", "--data", str(tiny_dump)])
    assert "lecot@high" in capsys.readouterr().err
    assert tev.main(["--model", "lecot-paper:logit@-50", "lecot-paper:logit@50", "--data", str(tiny_dump),
                     "--max-pairs", "3", "--no-baselines", "--threads", "1"]) == 0
    rows = {r.split("|")[1].strip(): r.split("|") for r in capsys.readouterr().out.splitlines()
            if r.startswith("| lecot")}
    assert float(rows["lecot-paper:logit@-50"][3]) > 0 and float(rows["lecot-paper:logit@50"][3]) == 0  # all, none
    with pytest.raises(SystemExit):
        tev.main(["--model", "lecot-wide", "--data", str(tiny_dump)])
    assert "not a pruner preset" in capsys.readouterr().err


def test_ratio_mutual_candidates_restrict_training_pairs(tiny_dump, tmp_path):
    pair = tdata.read_pairs(tiny_dump)[0]
    keep = tdata.candidate_mask(pair, "ratio-mutual")
    assert 0 < keep.sum() < len(keep)
    kept = tdata.restrict(pair, keep)
    assert kept["xs"].shape == (1, int(keep.sum()), 4) and kept["ys"].shape == (int(keep.sum()), 1)
    assert np.all(kept["ratios"] <= RATIO_THRESHOLD) and np.all(kept["mutuals"] > 0.5)
    np.testing.assert_array_equal(kept["xs"][0], pair["xs"].reshape(-1, 4)[keep])
    ds = tdata.CorrespondenceDataset(tiny_dump, candidates="ratio-mutual", min_corr=int(keep.sum()))
    assert 0 < len(ds) <= 8 and all(len(ds[i]["xs"]) >= keep.sum() for i in range(len(ds)))
    summary = _train("lecot", tiny_dump, tmp_path / "rm", 3, ["--candidates", "ratio-mutual", "--min-corr", "32"])
    assert summary["iterations"] == 3


def test_candidates_leaving_no_pair_name_the_file(tiny_dump, tmp_path):
    with pytest.raises(SystemExit, match="tiny.h5.*100000"):
        _train("lecot", tiny_dump, tmp_path / "none", 2, ["--candidates", "ratio-mutual", "--min-corr", "100000"])


def test_min_corr_below_the_networks_minimum_is_refused(tiny_dump, tmp_path):
    with pytest.raises(SystemExit, match="--min-corr 8: lecot needs at least 32"):
        _train("lecot", tiny_dump, tmp_path / "few", 2, ["--candidates", "ratio-mutual", "--min-corr", "8"])


def test_dump_candidates_are_the_pipelines_nn_ratio_matches(small_town, tmp_path):
    """The same features.h5, made by the extract stage: the NN-ratio (0.8, mutual) matches selected from a dump's
    stored side information are those of ``loc_pipeline.match`` with the default matcher."""
    from loc_pipeline import match
    from loc_pipeline.formats.io import names_to_pair, open_h5

    conf = config.load(overrides=["extract.max_keypoints=1024"])
    nn_ratio = conf["matcher"]
    assert (nn_ratio["name"], nn_ratio["ratio_threshold"], nn_ratio["do_mutual_check"]) == \
        ("nearest_neighbor", 0.8, True)
    source = tdump.load_colmap(small_town / "images_upright", small_town / "3D-models" / "reference")
    index = {v.name: i for i, v in enumerate(source.views)}
    overlap = json.loads((small_town / "scene.json").read_text())["db_overlap"]
    shares = sorted(((c, index[a], index[b]) for a, rows in overlap.items() for b, c in rows), reverse=True)
    pairs = [(i, j) for _, i, j in shares[:4]]
    settings = tdump.Settings(tdump.extract_conf(conf), tmp_path)
    features = tdump.source_features(source, settings, {i for p in pairs for i in p}, set())
    with open_h5(features) as f:
        assert json.loads(f.attrs["config"])["extract"] == tdump.extract_conf(conf)
    names = [(source.views[i].name, source.views[j].name) for i, j in pairs]
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in names))
    matches = match.main(nn_ratio, tmp_path / "pairs.txt", features, tmp_path / "matches.h5")
    cache = match.FeatureCache(features)
    kept = 0
    with open_h5(matches) as f:
        for (i, j), (a, b) in zip(pairs, names):
            fa, fb = (tdump.as_arrays(cache(n)) for n in (a, b))
            rec = tdump.make_pair(source.views[i], source.views[j], fa, fb)
            n = len(fa["keypoints"])
            for key, shape in (("xs", (1, n, 4)), ("ys", (n, 1)), ("ratios", (n,)), ("ratios1", (n,)),
                               ("mutuals", (n,)), ("sims", (n,))):
                assert np.shape(rec[key]) == shape, key
            selected = (rec["ratios"] <= 0.8) & (rec["ratios1"] <= 0.8) & (rec["mutuals"] > 0.5)
            m0 = f[names_to_pair(a, b)]["matches0"][()]
            at_threshold = (np.abs(rec["ratios"] - 0.8) < 1e-5) | (np.abs(rec["ratios1"] - 0.8) < 1e-5)
            assert np.array_equal(selected[~at_threshold], (m0 > -1)[~at_threshold])
            both = selected & (m0 > -1)
            x2 = tdump.normalize(fb["keypoints"][m0[both]], source.views[j].K)
            np.testing.assert_allclose(rec["xs"][0, both, 2:], x2, atol=1e-9)
            kept += int(both.sum())
    cache.close()
    assert kept > 100


def test_dump_cli_writes_format_3_from_the_extract_stage(small_town, tmp_path):
    """``--dataset custom``: features extracted into the work folder with the config's extract conf, reused by
    ``--features``; the dump's attributes record the format and that conf; a file of another conf is refused."""
    from loc_pipeline.formats.io import FormatError

    args = ["--dataset", "custom", "--images", str(small_town / "images_upright"), "--model",
            str(small_town / "3D-models" / "reference"), "--set", "extract.max_keypoints=512", "--max-pairs", "6",
            "--min-inliers", "1", "--night-fraction", "0.5", "--night-seed", "3"]
    out = tmp_path / "town.h5"
    assert tdump.main([*args, "--workdir", str(tmp_path / "work"), "--out", str(out)]) == 0
    attrs = tdata.read_attrs(out)
    conf = tdump.extract_conf(config.load(overrides=["extract.max_keypoints=512"]))
    assert attrs["dump_format"] == tdata.DUMP_FORMAT == 3
    assert attrs["extract"] == {**conf, "backend": "opencv"}
    features = Path(attrs["sources"]["images_upright"]["features"])
    assert features.parent == tmp_path / "work" / "images_upright" and features.exists()
    pairs = tdata.read_pairs(out)
    assert len(pairs) == 6
    for pair in pairs:
        n = pair["xs"].reshape(-1, 4).shape[0]
        assert 0 < n <= 512 and pair["ratios1"].shape == pair["sims"].shape == pair["mutuals"].shape == (n,)
        assert np.all((pair["ratios1"] >= 0) & (pair["ratios1"] <= 1)) and np.all(pair["sims"] <= 1.0 + 1e-6)
        assert pair["logscales"].shape == pair["doris"].shape == (n,) and np.all(np.isfinite(pair["logscales"]))
        assert np.all((pair["doris"] >= 0) & (pair["doris"] < 360)) and np.std(pair["logscales"]) > 0
    stamp = features.stat().st_mtime_ns
    again = tmp_path / "again.h5"
    assert tdump.main([*args, "--features", str(features), "--workdir", str(tmp_path / "work"),
                       "--out", str(again)]) == 0
    assert features.stat().st_mtime_ns == stamp
    for a, b in zip(pairs, tdata.read_pairs(again)):
        np.testing.assert_array_equal(a["xs"], b["xs"])
    with pytest.raises(FormatError, match="config"):
        tdump.main([*args, "--set", "extract.max_keypoints=256", "--features", str(features), "--out",
                    str(tmp_path / "other.h5")])


def test_geometry_quantities_are_each_candidates_scale_and_orientation_cues():
    fa = {"scales": np.array([2.0, 4.0]), "oris": np.array([10.0, 350.0])}
    fb = {"scales": np.array([1.0, 8.0, 4.0]), "oris": np.array([30.0, 5.0, 0.0])}
    q = tdump.geometry_quantities(fa, fb, np.array([2, 1]))
    np.testing.assert_allclose(q["logscales"], np.log([4.0 / 2.0, 8.0 / 4.0]), rtol=1e-6)
    np.testing.assert_allclose(q["doris"], [350.0, 15.0], atol=1e-4)
    assert tdump.geometry_quantities({"scales": fa["scales"]}, fb, np.array([0, 1])) == {}


def test_format_1_dumps_stay_readable_and_are_told_apart(tmp_path):
    old = tmp_path / "old.h5"
    pairs = tdump.geometric_pairs(2, np.random.default_rng(0), n_corr=64)
    for pair in pairs:
        del pair["ratios1"]
    tdata.write_pairs(old, pairs)
    assert tdata.read_attrs(old)["dump_format"] == 1
    back = tdata.read_pairs(old)
    assert "ratios1" not in back[0] and back[0]["ratios"].shape == (64,) and back[0]["mutuals"].shape == (64,)
    with pytest.raises(ValueError, match="format-1"):
        tdata.write_pairs(old, tdump.geometric_pairs(1, np.random.default_rng(1), n_corr=64), start=2,
                          attrs={"dump_format": tdata.DUMP_FORMAT})



def test_evaluate_sets_a_conf_value_and_names_it(tiny_dump, capsys):
    """``--set prosac_order=…`` reaches the matcher and names the rows; a key no model has, one another option sets
    or that does nothing here, or one the estimator ignores is refused."""
    from matchers.training import evaluate as tev
    args = ["--data", str(tiny_dump), "--max-pairs", "3", "--threads", "1"]
    rows = {}
    for order in ("decision", "mean"):
        assert tev.main(["--model", "lecot-paper:residual_or_logit", "oanet-paper", "--no-baselines", "--estimator",
                         "prosac", "--set", f"prosac_order={order}", *args]) == 0
        out = capsys.readouterr().out
        names = [r.split("|")[1].strip() for r in out.splitlines() if r.startswith(("| lecot", "| oanet"))]
        assert names == [f"lecot-paper:residual_or_logit [prosac_order={order}]", "oanet-paper"]
        rows[order] = next(r.split("|") for r in out.splitlines() if r.startswith("| lecot"))
    assert rows["decision"][2:4] == rows["mean"][2:4]  # the order changes the pose, not what is kept
    assert tev.pruner("lecot", None, "nn", "residual_or_logit", sets={"prosac_order": "mean"}).conf[
        "prosac_order"] == "mean"
    assert "prosac_order" not in tev.pruner("oanet", None, "nn", sets={"prosac_order": "mean"}).conf
    for model, bad, says in (("lecot", "prosac_order", "KEY=VALUE"), ("oanet", "prosac_order=mean", "no conf key of"),
                             ("lecot", "inlier_threshold=1", "the evaluator takes"),
                             ("lecot", "matcher.prosac_order=mean", "write prosac_order="),
                             ("lecot", "ransac=prosac", "the evaluator takes")):
        with pytest.raises(SystemExit):
            tev.main(["--model", model, "--estimator", "prosac", "--set", bad, *args])
        assert says in capsys.readouterr().err
    with pytest.raises(SystemExit):  # RANSAC has no order to change
        tev.main(["--model", "lecot", "--set", "prosac_order=mean", *args])
    assert "only with --estimator prosac" in capsys.readouterr().err


def test_evaluate_scores_any_lecot_file_under_ransac_and_names_the_fitted_order_under_prosac(tiny_dump, capsys):
    """Only PROSAC reads a PROSAC order: under RANSAC the lecot preset scores a file that records no fitted order
    (here its NN-ratio file, on every 1-NN match); under PROSAC the command stops with one error line that says what
    to set."""
    from matchers.training import evaluate as tev
    args = ["--model", "lecot", "--candidates", "nn", "--data", str(tiny_dump), "--max-pairs", "2", "--no-baselines",
            "--threads", "1"]
    assert tev.main(args) == 0
    assert "| lecot on nn candidates |" in capsys.readouterr().out
    assert tev.main([*args, "--estimator", "prosac"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: lecot.prosac_order 'fitted' needs meta.order_weights") and "lecot_ratio.pth" in err
    assert tev.main([*args, "--estimator", "prosac", "--set", "prosac_order=decision"]) == 0
