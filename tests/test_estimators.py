"""The named essential-matrix estimators (matchers.estimators), the pruners' post-step by name, and the relative-pose
evaluator's --estimator, --oracle and --candidate-recall."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import matchers
from loc_pipeline import dump as tdump
from matchers import estimators
from matchers.base import ConfigError
from untrained import PAPER, untrained
from matchers.training import data as tdata
from matchers.training import evaluate as tev
from matchers.training import metrics

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def planted(n_in: int = 120, n_out: int = 80, seed: int = 0):
    """Calibrated points (N, 2) of ``n_in`` 3D points seen by two cameras (R, t known) with 0.1 px noise, then
    ``n_out`` outliers at least 20 px (0.04 calibrated) from their epipolar line; and which are inliers."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 2, (n_in, 2)), rng.uniform(4, 8, n_in)]
    R, t = cv2.Rodrigues(np.array([0.0, 0.15, 0.02]))[0], np.array([-1.0, 0.1, 0.05])
    x0 = X[:, :2] / X[:, 2:] + rng.normal(0, 0.1 / 500, (n_in, 2))
    Y = X @ R.T + t
    x1 = Y[:, :2] / Y[:, 2:] + rng.normal(0, 0.1 / 500, (n_in, 2))
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    out0, out1 = [], []
    while len(out0) < n_out:
        a, b = rng.uniform([-0.64, -0.48], [0.64, 0.48], (2, 2))
        line = E @ np.r_[a, 1.0]
        if abs(line @ np.r_[b, 1.0]) / np.hypot(*line[:2]) > 0.04:
            out0.append(a)
            out1.append(b)
    return np.r_[x0, out0], np.r_[x1, out1], R, t, np.arange(n_in + n_out) < n_in


@pytest.mark.parametrize("method", estimators.METHODS)
def test_each_method_recovers_the_planted_pose(method):
    if method == "pycolmap":
        pytest.importorskip("pycolmap")
    x0, x1, R, t, inlier = planted()
    confidence = np.where(inlier, 0.9, 0.2) + np.random.default_rng(1).uniform(0, 0.05, len(inlier))
    cv2.setRNGSeed(0)
    E, keep = estimators.fit_essential(x0, x1, method, confidence=confidence)
    assert E is not None and keep.shape == inlier.shape
    assert not keep[~inlier].any(), f"{method}: {int(keep[~inlier].sum())} planted outliers kept"
    assert keep[inlier].mean() >= 0.9, f"{method}: only {int(keep[inlier].sum())} of {int(inlier.sum())} inliers"
    err_q, err_t = metrics.eval_decompose(x0, x1, R, t, method=method, confidence=confidence)
    assert np.degrees(max(err_q, err_t)) < 2.0, f"{method}: pose off by {np.degrees(max(err_q, err_t)):.2f}°"


def sharing(seed: int, n_in: int = 60, n_out: int = 100):
    """Calibrated points of ``n_in`` inliers (no noise) and ``n_out`` outliers, half of which reuse an inlier's
    keypoint in the second image, as wide candidates without the mutual check do."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-1, 1, (n_in, 2)), rng.uniform(4, 8, n_in)]
    R, t = cv2.Rodrigues(np.array([0.05, 0.2, 0.02]))[0], np.array([1.0, 0.1, 0.05])
    Y = X @ R.T + t
    x0, x1 = X[:, :2] / X[:, 2:], Y[:, :2] / Y[:, 2:]
    o0, o1 = rng.uniform(-0.5, 0.5, (n_out, 2)), rng.uniform(-0.5, 0.5, (n_out, 2))
    o1[: n_out // 2] = x1[rng.integers(0, n_in, n_out // 2)]
    return np.r_[x0, o0], np.r_[x1, o1], np.arange(n_in + n_out) < n_in


def test_ransac_retries_a_degenerate_sample_abort_with_a_new_generator_state():
    """OpenCV 5.1's cv2.RANSAC aborts on a degenerate minimal sample, the same way on every call; fit_essential's
    retry (USAC's plain RANSAC, new state) fits the scene instead of giving up."""
    aborted = []
    for seed in range(40):
        x0, x1, inlier = sharing(seed)
        try:
            cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=estimators.PROB,
                                 threshold=1e-3, maxIters=estimators.MAX_ITERS)
        except cv2.error:
            aborted.append(seed)
    assert aborted, "no scene made cv2.RANSAC abort: the retry is untested"
    for seed in aborted:
        x0, x1, inlier = sharing(seed)
        assert estimators.fit_essential(x0, x1, "ransac", retries=1)[0] is None
        E, keep = estimators.fit_essential(x0, x1, "ransac")
        assert E is not None, f"scene {seed}: no fit after the retries"
        assert keep[inlier].mean() >= 0.9 and keep[~inlier].mean() <= 0.05, f"scene {seed}"


def test_prosac_returns_the_mask_in_the_callers_order():
    x0, x1, _, _, inlier = planted(seed=2)
    confidence = np.random.default_rng(3).uniform(size=len(x0))
    E, keep = estimators.fit_essential(x0, x1, "prosac", confidence=confidence)
    perm = np.random.default_rng(4).permutation(len(x0))
    E2, keep2 = estimators.fit_essential(x0[perm], x1[perm], "prosac", confidence=confidence[perm])
    # OpenCV sees the same sorted points with the same USAC seed both times, so the fits are the same
    assert np.array_equal(E, E2)
    assert np.array_equal(keep2, keep[perm])
    assert keep[inlier].mean() > 0.9 and not keep[~inlier].any()


def test_prosac_samples_the_points_in_descending_confidence(monkeypatch):
    x0, x1, _, _, _ = planted(n_in=20, n_out=10, seed=5)
    confidence = np.random.default_rng(6).uniform(size=len(x0))
    seen = {}
    real = cv2.findEssentialMat

    def spy(p0, p1, *args, **kwargs):
        seen["x0"], seen["method"] = p0.copy(), kwargs["method"]
        return real(p0, p1, *args, **kwargs)
    monkeypatch.setattr(estimators.cv2, "findEssentialMat", spy)
    estimators.fit_essential(x0, x1, "prosac", confidence=confidence)
    assert seen["method"] == cv2.USAC_PROSAC
    assert np.array_equal(seen["x0"], x0[np.argsort(-confidence)])


def test_an_unknown_method_is_a_config_error_naming_the_choices():
    x0, x1, _, _, _ = planted(n_in=10, n_out=2)
    with pytest.raises(ConfigError, match="ransac"):
        estimators.fit_essential(x0, x1, "lmeds")
    with pytest.raises(ConfigError, match=r"lecot\.ransac.*prosac"):
        matchers.get("lecot")(untrained("lecot", ransac="usac"))


@pytest.mark.parametrize("method", ["prosac", "magsac"])
def test_the_pruner_post_step_by_name_orders_by_the_decisions_confidence(method, monkeypatch):
    """The network keeps everything and is confident in the inliers; the post-step removes the outliers and, for
    PROSAC, is handed the decision's confidence of the matches it filters."""
    x0, x1, _, _, inlier = planted(n_in=60, n_out=40, seed=7)
    n = len(x0)
    kp = [torch.from_numpy(x @ K[:2, :2].T + K[:2, 2] - 0.5).float()[None] for x in (x0, x1)]
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, n, generator=torch.Generator().manual_seed(0)), dim=1)
    K_t = torch.from_numpy(K).float()[None]
    data = {"keypoints0": kp[0], "keypoints1": kp[1], "descriptors0": d0, "descriptors1": d0.clone(),
            "image_size0": torch.tensor([[640.0, 480.0]]), "image_size1": torch.tensor([[640.0, 480.0]]),
            "K0": K_t, "K1": K_t}
    model = matchers.get("oanet")(untrained("oanet", PAPER, ransac=method)).eval()
    confidence = torch.from_numpy(np.where(inlier, 0.9, 0.6) + np.linspace(0, 0.01, n)).float()[None]
    model.decide = lambda out: (torch.ones_like(confidence, dtype=torch.bool), confidence)
    calls = []
    real = matchers.pruner.ransac_filter
    monkeypatch.setattr(matchers.pruner, "ransac_filter", lambda *a: calls.append(a) or real(*a))
    kept = (model(data)["matches0"][0] == torch.arange(n)).numpy()
    assert calls and calls[0][2] == method
    np.testing.assert_allclose(calls[0][4], confidence[0].numpy())
    assert not kept[~inlier].any(), f"{int(kept[~inlier].sum())} planted outliers survived"
    assert kept[inlier].mean() >= 0.9


@pytest.fixture(scope="module")
def small_dump(tmp_path_factory):
    path = tmp_path_factory.mktemp("estim") / "pairs.h5"
    tdata.write_pairs(path, tdump.geometric_pairs(6, np.random.default_rng(11), n_corr=300))
    return path


def _legacy_errors(pairs, masks, seed=0):
    """The pose errors of the evaluator's RANSAC before matchers.estimators: cv2.RANSAC with five tries, recoverPose
    on every 3×3 solution, the one with most cheirality inliers kept."""
    cv2.setRNGSeed(seed)
    errors = []
    for p, mask in zip(pairs, masks):
        xs = np.ascontiguousarray(p["xs"].reshape(-1, 4)[mask], np.float64)
        p1, p2 = np.ascontiguousarray(xs[:, :2]), np.ascontiguousarray(xs[:, 2:])
        E = inl = None
        for _ in range(5):
            try:
                E, inl = cv2.findEssentialMat(p1, p2, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=1e-3)
                break
            except cv2.error:
                E = None
        if len(p1) < 5 or E is None or E.size == 0:
            errors.append(metrics.FAIL)
            continue
        best, R, t = 0, None, None
        for Ei in np.split(E, len(E) // 3):
            n, Ri, ti, _ = cv2.recoverPose(Ei, p1, p2, mask=inl.copy())
            if n > best:
                best, R, t = n, Ri, ti
        errors.append(metrics.FAIL if R is None else metrics.evaluate_R_t(p["Rs"].reshape(3, 3), p["ts"], R, t))
    return errors


def test_evaluator_ransac_rows_are_todays(small_dump, capsys):
    """--estimator ransac (the default) gives the NN-ratio (0.8, mutual) baseline the errors of the evaluator's
    own RANSAC before the estimators module, to the bit (the same OpenCV calls in the same process)."""
    pairs = tdata.read_pairs(small_dump)
    masks = [tdata.candidate_mask(p, "ratio-mutual") for p in pairs]
    cv2.setRNGSeed(0)
    rows = tev.evaluate_baseline(pairs, ratio=0.8, mutual=True, estimator="ransac")
    assert [(r["err_q_ransac"], r["err_t_ransac"]) for r in rows] == _legacy_errors(pairs, masks)
    args = ["--data", str(small_dump), "--model", "--threads", "1"]
    assert tev.main(args) == 0
    default = capsys.readouterr().out
    assert tev.main(args + ["--estimator", "ransac"]) == 0
    assert capsys.readouterr().out == default
    expected = 100 * metrics.pose_map(*zip(*_legacy_errors(pairs, masks)))["mAP5"]
    row = next(line for line in default.splitlines() if line.startswith("| NN-ratio(0.8, mutual) + RANSAC |"))
    assert row.split("|")[5].strip() == f"{expected:.2f}"


def test_evaluator_oracle_headroom_and_candidate_recall(small_dump, capsys):
    assert tev.main(["--data", str(small_dump), "--model", "--threads", "1", "--estimator", "prosac", "--oracle",
                     "--candidate-recall"]) == 0
    out = capsys.readouterr().out
    assert "mAP5° PROSAC" in out and "headroom closed" in out
    rows = {line.split("|")[1].strip(): line.split("|") for line in out.splitlines() if line.startswith("| ")}
    assert rows[f"{tev.ORACLE} + PROSAC"][-2].strip() == "100.0"
    assert rows["NN-ratio(0.8, mutual) + PROSAC"][-2].strip() == "0.0"
    recall = {kind: float(rows[kind][4]) for kind in tev.RECALL_KINDS}
    assert recall["nn"] == 100.0
    assert recall["wide"] >= recall["ratio-mutual"] and recall["ratio-mutual"] < 100.0


@pytest.mark.parametrize("method", estimators.DRAW_METHODS)
def test_draws_are_reproducible_fits_and_only_for_ransac_and_prosac(method):
    """Draw k >= 1 of 'ransac' is USAC's plain RANSAC with states of its own, of 'prosac' USAC's PROSAC: the same
    draw gives the same fit, and the draws recover the planted inliers; other methods have no draws."""
    x0, x1, _, _, inlier = planted(seed=3)
    order = np.random.default_rng(0).random(len(x0)) + inlier
    fits = {k: estimators.fit_essential(x0, x1, method, confidence=order, draw=k)[1] for k in (1, 2)}
    assert np.array_equal(fits[1], estimators.fit_essential(x0, x1, method, confidence=order, draw=1)[1])
    for keep in fits.values():
        assert keep[inlier].mean() >= 0.9 and keep[~inlier].mean() <= 0.05
    with pytest.raises(ValueError, match="have draws"):
        estimators.fit_essential(x0, x1, "magsac", draw=1)


def test_prosac_spelled_out_is_opencvs_prosac():
    """State 0 of ``prosac_params`` gives ``cv2.USAC_PROSAC``'s E and mask (the parameters of its draws)."""
    for seed in (3, 4, 5):
        x0, x1, _, _, inlier = planted(seed=seed)
        order = np.argsort(-(np.random.default_rng(seed).random(len(x0)) + inlier), kind="stable")
        a, b = np.ascontiguousarray(x0[order]), np.ascontiguousarray(x1[order])
        E0, m0 = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.USAC_PROSAC, prob=estimators.PROB,
                                      threshold=1e-3, maxIters=estimators.MAX_ITERS)
        K, d = np.eye(3), np.zeros((1, 5))
        E, m = cv2.findEssentialMat(a, b, K, K, d, d, params=estimators.prosac_params(1e-3, estimators.PROB, 0))
        assert np.array_equal(E, E0) and np.array_equal(m, m0)


def test_evaluator_draws_table_averages_draw_zero_and_the_others(small_dump, capsys):
    """--draws K adds mean ± sd over K RANSAC draws, whose draw 0 is the main table's row; refused off RANSAC."""
    args = ["--data", str(small_dump), "--model", "--threads", "1", "--oracle"]
    assert tev.main(args + ["--draws", "3"]) == 0
    out = capsys.readouterr().out
    main_table, draws = out.split("RANSAC draws each")[0].split("| method | mAP5° RANSAC, mean")
    first = {line.split("|")[1].strip(): float(line.split("|")[5]) for line in main_table.splitlines()
             if line.startswith("| ") and "method" not in line and "---" not in line}
    pairs = tdata.read_pairs(small_dump)
    rows = tev.evaluate_baseline(pairs, ratio=0.8, mutual=True, draws=3)
    per_draw = metrics.summarize(rows)["mAP5_ransac_draws"]
    assert len(per_draw) == 3 and 100 * per_draw[0] == pytest.approx(first["NN-ratio(0.8, mutual) + RANSAC"], abs=0.01)
    line = next(x for x in draws.splitlines() if x.startswith("| NN-ratio(0.8, mutual) + RANSAC |"))
    assert line.split("|")[2].strip().startswith(f"{100 * np.mean(per_draw):.2f} ± ")
    assert line.split("|")[-2].strip() == "0.0"
    with pytest.raises(SystemExit):
        tev.main(args + ["--draws", "3", "--estimator", "magsac"])
    assert tev.main(args + ["--draws", "3", "--estimator", "prosac"]) == 0
    out = capsys.readouterr().out
    assert "| method | mAP5° PROSAC, mean ± sd |" in out and "3 PROSAC draws each" in out
    rows = tev.evaluate_baseline(pairs, ratio=0.8, mutual=True, estimator="prosac", draws=3)
    first_prosac = 100 * metrics.summarize(rows)["mAP5_ransac_draws"][0]
    line = next(x for x in out.splitlines() if x.startswith("| NN-ratio(0.8, mutual) + PROSAC |"))
    assert float(line.split("|")[5]) == pytest.approx(first_prosac, abs=0.01)
