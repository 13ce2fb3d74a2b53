"""Training stack: data format, losses falling, exact resume, the mAP protocol, bundled weights vs NN + RANSAC."""
from __future__ import annotations

import csv
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from matchers.training import data as tdata
from loc_pipeline import dump as tdump
from matchers.nets.geometry import episym_np, essential_np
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
    args = parse_args(["--model", model, "--train", str(dump), "--iters", str(iters), "--batch", "4",
                       "--num-corr", "64", "--out", str(out), "--threads", "1", "--seed", "1", "--log-every", "1",
                       "--val-every", "1000", "--save-every", "1000", "--geo-warmup", "5", "--no-progress", *extra])
    return train(args)


def test_oanet_format_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    pairs = tdump.geometric_pairs(3, rng, n_corr=100)
    path = tmp_path / "pairs.h5"
    assert tdata.write_pairs(path, pairs) == 3
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == sorted(tdata.KEYS)
        assert sorted(f["xs"].keys()) == ["0", "1", "2"]
        assert f["xs"]["1"].shape == (1, 100, 4) and f["xs"]["1"].dtype == np.float32
        assert f["ys"]["0"].shape == (100, 1) and f["Rs"]["0"].shape == (3, 3) and f["ts"]["0"].shape == (3, 1)
        assert f["f1s"]["2"].shape == (1, 2) and f["cx1s"]["0"].shape == (1,)
    back = tdata.read_pairs(path)
    for a, b in zip(pairs, back):
        for key in tdata.KEYS:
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
    a = parse_args(["--model", "lecot", "--train", "x.h5", "--iters", "1", "--resume", "ck.pth"])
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
    views = [tdump.View(n, None, np.eye(3), np.eye(3), np.zeros(3)) for n in ("a", "b", "q")]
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


def test_bundled_model_beats_nn_ransac():
    castle = SHARED / "data" / "strecha" / "castle-P19"
    if not castle.is_dir():
        pytest.skip(f"real data not found at {castle} (the shared data folder is absent on this machine)")
    bundled = [m for m in ("lecot", "oanet", "cne") if (WEIGHTS / f"{m}.pth").exists()]
    if not bundled:
        pytest.skip(f"no bundled weights in {WEIGHTS}")
    import cv2
    from matchers.training.evaluate import evaluate_baseline, evaluate_model, load_model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    views = tdump.load_strecha(castle)[:6]
    pairs = tdump.dump_views(views, 60.0, 15, 2000, None, np.random.default_rng(0))
    assert len(pairs) >= 6
    cv2.setRNGSeed(0)
    base = metrics.summarize(evaluate_baseline(pairs))["mAP20_ransac"]
    scores = {}
    for m in bundled:
        cv2.setRNGSeed(0)
        scores[m] = metrics.summarize(evaluate_model(load_model(m), m, pairs))["mAP20_ransac"]
    torch.set_num_threads(threads)
    assert max(scores.values()) > base, (scores, base)


def test_val_metric_with_ransac_selects_and_logs(tiny_dump, tmp_path):
    args = ["--val", str(tiny_dump), "--val-every", "2", "--val-metric", "mAP5_ransac"]
    summary = _train("cne", tiny_dump, tmp_path, 4, args)
    with open(tmp_path / "log.csv") as f:
        vals = [r for r in csv.DictReader(f) if r["val_mAP5_ransac"]]
    assert len(vals) == 2 and all(0.0 <= float(r["val_mAP5_ransac"]) <= 1.0 for r in vals)
    assert summary["best_acc"] == max(float(r["val_mAP5_ransac"]) for r in vals)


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


def test_kitti_loader_and_frame_gap_pairs():
    seq = SHARED / "data" / "train" / "kitti-1"
    if not seq.is_dir():
        pytest.skip(f"real data not found at {seq} (the shared data folder is absent on this machine)")
    views = tdump.load_kitti(seq)
    assert len(views) == 51 and views[0].K[0, 0] == pytest.approx(707.0912)
    np.testing.assert_allclose(views[0].R, np.eye(3), atol=1e-9)
    centre = -views[1].R.T @ views[1].t
    np.testing.assert_allclose(centre, [-1.401751e-02, -2.820321e-02, 1.198998], atol=1e-6)  # poses.txt line 2
    pairs = tdump.frame_gap_pairs(views, range(2, 9))
    assert (0, 1) not in pairs and (0, 2) in pairs and (2, 0) in pairs and (0, 9) not in pairs
    recs = tdump.dump_views(views[:12], 60.0, 15, 1000, None, np.random.default_rng(0), "kitti",
                            tdump.frame_gap_pairs(views[:12], range(3, 4)), night_fraction=0.5, night_base_seed=1)
    assert len(recs) >= 10
    assert np.mean([float((r["ys"] < 1e-4).mean()) for r in recs]) > 0.1


def test_evaluate_lecot_decisions_as_rows(tiny_dump, capsys):
    from matchers.training import evaluate as tev
    if not (WEIGHTS / "lecot.pth").exists():
        pytest.skip(f"no bundled LeCoT weights in {WEIGHTS}")
    assert tev.main(["--model", "lecot", "lecot:logit", "lecot:residual_or_logit", "--data", str(tiny_dump),
                     "--max-pairs", "3", "--no-baselines", "--threads", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| lecot")]
    assert [r.split("|")[1].strip() for r in rows] == ["lecot", "lecot:logit", "lecot:residual_or_logit"]
    recall = [float(r.split("|")[3]) for r in rows]
    assert recall[2] >= max(recall[0], recall[1]) - 1e-9  # the union keeps at least what either keeps


def test_ratio_mutual_candidates_restrict_training_pairs(tiny_dump, tmp_path):
    pair = tdata.read_pairs(tiny_dump)[0]
    keep = tdata.candidate_mask(pair, "ratio-mutual")
    assert 0 < keep.sum() < len(keep)
    kept = tdata.restrict(pair, keep)
    assert kept["xs"].shape == (1, int(keep.sum()), 4) and kept["ys"].shape == (int(keep.sum()), 1)
    assert np.all(kept["ratios"] <= tdata.RATIO) and np.all(kept["mutuals"] > 0.5)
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
