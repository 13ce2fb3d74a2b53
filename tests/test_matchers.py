"""The pruning matchers behind hloc's contract: weights policy, degenerate sizes, batching (hloc itself:
tests/test_hloc.py)."""

import cv2
import numpy as np
import pytest
import torch

import matchers
from matchers.base import ConfigError
from matchers.candidates import candidate_mask, nearest_neighbors
from matchers.presets import NN_RATIO_CANDIDATES, PRESETS
from matchers.pruner import MissingWeightsError
from numerics import SCORE_TOL, assert_decisions_agree
from test_candidates import candidate_pair_data, reverse_ratio_pairs
from untrained import PAPER, untrained

pytestmark = pytest.mark.numerics  # rerun under other kernels (tests/test_other_kernels.py)

PRUNERS = ["lecot", "oanet", "cne"]


def pair_data(n0, n1, batch=1, seed=0, size=(640.0, 480.0)):
    g = torch.Generator().manual_seed(seed)
    d0 = torch.nn.functional.normalize(torch.randn(batch, 128, n0, generator=g), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(batch, 128, n1, generator=g), dim=1)
    return {"keypoints0": torch.rand(batch, n0, 2, generator=g) * 400,
            "keypoints1": torch.rand(batch, n1, 2, generator=g) * 400,
            "descriptors0": d0, "descriptors1": d1,
            "image_size0": torch.tensor([size] * batch), "image_size1": torch.tensor([size] * batch)}


@pytest.fixture(scope="module")
def random_models():
    torch.manual_seed(0)
    return {name: matchers.get(name)(untrained(name, PAPER)).eval() for name in PRUNERS}


def test_registry_has_all_matchers():
    assert set(matchers.available()) >= {"nearest_neighbor", "lecot", "oanet", "cne"}


@pytest.mark.parametrize("name", PRUNERS)
def test_missing_weights_refuse_to_run(name, tmp_path):
    with pytest.raises(MissingWeightsError, match="random"):
        matchers.get(name)({"weights": str(tmp_path / "nothing.pth")})


@pytest.mark.parametrize("name", PRUNERS)
def test_unknown_key_is_refused(name):
    with pytest.raises(ConfigError, match="valid keys"):
        matchers.get(name)(untrained(name, inlier_thresh=0.1))


@pytest.mark.parametrize("name", PRUNERS)
@pytest.mark.parametrize("n0", [0, 1, 7, 8, 40])
def test_small_inputs_give_valid_outputs(random_models, name, n0):
    model = random_models[name]
    out = model(pair_data(n0, 50))
    m = out["matches0"]
    assert m.shape == (1, n0) and m.dtype == torch.long
    assert ((m >= -1) & (m < 50)).all()
    assert out["matching_scores0"].shape == (1, n0)
    assert ((out["matching_scores0"] >= 0) & (out["matching_scores0"] <= 1)).all()
    if n0 < model.net.min_points:
        assert (m == -1).all()


def test_small_input_nn_fallback():
    model = matchers.get("lecot")(untrained("lecot", PAPER, small_input="nn")).eval()
    out = model(pair_data(10, 50))
    assert (out["matches0"] > -1).all()


@pytest.mark.parametrize("name", PRUNERS)
def test_the_ratio_presets_candidates_are_the_nn_ratio_matches(name):
    """The ``-ratio`` presets give the pruner exactly what NN-ratio (0.8, mutual) keeps, and pass a small set on.

    On the reverse-ratio case a -> b passes its own ratio test and is mutual, but b's ratio fails: hloc's NN-ratio
    rejects it, and so must the pruner (a one-way ratio test with the mutual check would keep it)."""
    desc0, desc1 = reverse_ratio_pairs()
    data = candidate_pair_data(desc0, desc1)
    nn_ratio = matchers.get("nearest_neighbor")({"ratio_threshold": 0.8, "do_mutual_check": True})(data)["matches0"]
    assert int(nn_ratio[0, 0]) == -1 and int(nn_ratio[0, 3]) == 2
    out = matchers.get(name)(untrained(name, NN_RATIO_CANDIDATES, ransac=None)).eval()(data)
    assert torch.equal(out["matches0"], nn_ratio)
    mutual_only = matchers.get(name)(untrained(name, ratio_threshold=None, do_mutual_check=True, ransac=None))
    mutual_only = mutual_only.eval()(data)
    assert int(mutual_only["matches0"][0, 0]) == 0, "without the ratio test a -> b is mutual and kept"


@pytest.mark.parametrize("name", PRUNERS)
def test_default_candidates_are_the_wide_ones(name):
    """By default (the preset of the same name) the pruner is given every 1-NN match up to ratio 0.95 without the
    mutual check: the candidate NN-ratio rejects by the reverse ratio and a one-way match are both given."""
    model = matchers.get(name)(untrained(name, ransac=None)).eval()
    assert (model.conf["ratio_threshold"], model.conf["do_mutual_check"]) == (0.95, False)
    cands = nearest_neighbors(*reverse_ratio_pairs())
    given = model.given(cands)
    assert torch.equal(given, candidate_mask(cands, 0.95, None, mutual_check=False))
    assert (given & ~candidate_mask(cands, 0.8, None, mutual_check=True)).any(), "wider than NN-ratio's matches"


@pytest.mark.parametrize("name", PRUNERS)
def test_batched_equals_one_by_one(random_models, name):
    """A batch of 3 and one pair at a time take different kernels: scores agree, decisions up to rare rounding flips."""
    model = random_models[name]
    data = pair_data(96, 80, batch=3, seed=3)
    batched = model(data)
    for k in range(3):
        single = model({key: v[k:k + 1] for key, v in data.items()})
        assert_decisions_agree(batched["matches0"][k], batched["matching_scores0"][k], single["matches0"][0],
                               single["matching_scores0"][0], score_atol=SCORE_TOL[name], margin=SCORE_TOL[name],
                               label=f"{name} pair {k}")


def test_intrinsics_are_used_when_given(random_models):
    data = pair_data(64, 64)
    assert random_models["oanet"](data)["normalization"] == "pseudo_intrinsics"
    K = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]])
    assert random_models["oanet"]({**data, "K0": K, "K1": K})["normalization"] == "intrinsics"


def test_ratio_prefilter_only_keeps_candidates_that_pass():
    model = matchers.get("oanet")(untrained("oanet", NN_RATIO_CANDIDATES, small_input="nn", ransac=None)).eval()
    data = pair_data(60, 60, seed=5)
    d0, d1 = data["descriptors0"].clone(), data["descriptors1"].clone()
    d1[:, :, :30] = torch.nn.functional.normalize(d0[:, :, :30] + 0.05 * torch.randn(1, 128, 30), dim=1)
    data.update(descriptors1=d1)
    given = candidate_mask(nearest_neighbors(d0, d1), 0.8, None, mutual_check=True)
    kept = model(data)["matches0"] > -1
    assert kept.any() and not (kept & ~given).any()


def planted_pair(n_in: int = 60, n_out: int = 40, seed: int = 0) -> tuple[dict, np.ndarray]:
    """Keypoints of ``n_in`` 3D points seen by two calibrated cameras (R, t known) and ``n_out`` outliers at least
    20 px from their epipolar line; descriptors make every keypoint of image 0 the 1-NN of its twin."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-2, 2, (n_in, 2)), rng.uniform(4, 8, n_in)]
    R, t = cv2.Rodrigues(np.array([0.0, 0.15, 0.02]))[0], np.array([-1.0, 0.1, 0.05])

    def project(P):
        return (P @ K.T)[:, :2] / P[:, 2:]
    kp0, kp1 = project(X), project(X @ R.T + t)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    out0, out1 = [], []
    while len(out0) < n_out:
        a, b = rng.uniform([0, 0], [640, 480], (2, 2))
        line = F @ np.r_[a, 1.0]
        if abs(line @ np.r_[b, 1.0]) / np.hypot(*line[:2]) > 20:
            out0.append(a)
            out1.append(b)
    kp0, kp1 = np.r_[kp0, out0], np.r_[kp1, out1]
    n = n_in + n_out
    d0 = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(1, 128, n))).float(), dim=1)
    K_t = torch.from_numpy(K).float()[None]
    data = {"keypoints0": torch.from_numpy(kp0).float()[None], "keypoints1": torch.from_numpy(kp1).float()[None],
            "descriptors0": d0, "descriptors1": d0.clone(), "image_size0": torch.tensor([[640.0, 480.0]]),
            "image_size1": torch.tensor([[640.0, 480.0]]), "K0": K_t, "K1": K_t}
    return data, np.arange(n) < n_in


@pytest.mark.parametrize("method", ["opencv", "pycolmap"])
@pytest.mark.parametrize("name", PRUNERS)
def test_ransac_post_step_removes_planted_outliers(name, method):
    """The network is told to keep everything, so what is dropped is the post-step's decision."""
    if method == "pycolmap":
        pytest.importorskip("pycolmap")
    data, inlier = planted_pair()
    model = matchers.get(name)(untrained(name, PAPER, ransac=method)).eval()
    model.decide = lambda out: (torch.ones_like(out["residuals"], dtype=torch.bool),
                                torch.full_like(out["residuals"], 0.5))
    cv2.setRNGSeed(0)
    kept = (model(data)["matches0"][0] == torch.arange(len(inlier))).numpy()
    assert not kept[~inlier].any(), f"{int(kept[~inlier].sum())} planted outliers survived"
    assert kept[inlier].mean() >= 0.9, f"only {int(kept[inlier].sum())} of {int(inlier.sum())} inliers kept"


@pytest.mark.parametrize("name", PRUNERS)
def test_min_matches_empties_a_pair_that_keeps_too_few(name):
    """A pair keeping 12 matches keeps them under ``min_matches: 12`` and none under 13."""
    data, inlier = planted_pair()

    def kept(min_matches):
        model = matchers.get(name)(untrained(name, PAPER, min_matches=min_matches)).eval()
        model.decide = lambda out: (torch.arange(out["residuals"].shape[-1]).expand_as(out["residuals"]) < 12,
                                    torch.full_like(out["residuals"], 0.5))
        return int((model(data)["matches0"][0] >= 0).sum())
    assert kept(12) == 12
    assert kept(13) == 0


def test_min_matches_applies_to_a_set_too_small_for_the_network():
    """LeCoT takes 32 candidates or more; 21 are returned unpruned (``small_input: nn``) unless ``min_matches``
    asks for more."""
    data, _ = planted_pair(n_in=20, n_out=1)
    conf = untrained("lecot", PAPER, small_input="nn")
    for min_matches, expected in ((21, 21), (22, 0)):
        model = matchers.get("lecot")({**conf, "min_matches": min_matches}).eval()
        assert int((model(data)["matches0"][0] >= 0).sum()) == expected


@pytest.mark.parametrize("value", [-1, 1.5, True, "15"])
def test_min_matches_must_be_a_whole_number(value):
    with pytest.raises(ConfigError, match="min_matches"):
        matchers.get("lecot")(untrained("lecot", min_matches=value))


def test_lecot_decisions_residual_logit_and_their_union():
    torch.manual_seed(0)
    data = pair_data(200, 200, seed=1)
    kept = {}
    for decision in ("residual", "logit", "residual_or_logit"):
        model = matchers.get("lecot")(untrained("lecot", PAPER, decision=decision)).eval()
        torch.manual_seed(0)
        model.net.load_state_dict(matchers.get("lecot")(untrained("lecot")).net.state_dict())
        out = model(data)
        kept[decision] = out["matches0"][0] > -1
        scores = out["matching_scores0"][0]
        assert ((scores[kept[decision]] >= 0.5) & (scores[kept[decision]] <= 1)).all()
    assert (kept["residual_or_logit"] == (kept["residual"] | kept["logit"])).all()
    with pytest.raises(ConfigError, match="decision"):
        matchers.get("lecot")(untrained("lecot", decision="vote"))


@pytest.mark.parametrize("name,key", [("lecot", "logit_threshold"), ("oanet", "inlier_threshold"),
                                      ("cne", "inlier_threshold")])
def test_the_logit_cut_decides_and_centres_the_confidence(name, key):
    """A pruner keeps exactly the candidates whose logit is above its cut, and its confidence is 0.5 at the cut, so
    PROSAC's order is the logit's whatever the cut."""
    logits = torch.tensor([[-3.0, -0.2, 0.4, 0.9, 1.1, 2.5]])
    out = {"logits": [logits, logits], "residuals": torch.full_like(logits, 1.0)}
    for cut in (0.0, 1.0):
        conf = untrained(name, **{key: cut}, **({"decision": "logit"} if name == "lecot" else {}))
        keep, confidence = matchers.get(name)(conf).decide(out)
        assert keep.tolist() == (logits > cut).tolist()
        torch.testing.assert_close(confidence, torch.sigmoid(logits - cut))
        assert (confidence[keep] > 0.5).all() and (confidence[~keep] <= 0.5).all()


def test_lecot_prosac_order_is_its_decision_or_the_mean_of_its_two_rules_scores():
    """``prosac_order`` changes the order PROSAC samples in, never what LeCoT keeps or the confidence it writes."""
    logits = torch.tensor([[-3.0, -0.2, 0.4, 0.9, 1.1, 2.5]])
    residuals = torch.tensor([[1e-6, 5e-5, 2e-4, 1e-3, 1e-5, 3e-4]])
    out = {"logits": [logits, logits], "residuals": residuals}
    residual_score, logit_score = 1e-4 / (1e-4 + residuals), torch.sigmoid(logits)
    decided = {}
    for order in ("decision", "mean"):
        model = matchers.get("lecot")(untrained("lecot", prosac_order=order))
        decided[order] = model.decide(out)
        expected = decided[order][1] if order == "decision" else (residual_score + logit_score) / 2
        torch.testing.assert_close(model.order(out, decided[order][1]), expected)
    assert all((a == b).all() for a, b in zip(decided["decision"], decided["mean"]))
    with pytest.raises(ConfigError, match="prosac_order"):
        matchers.get("lecot")(untrained("lecot", prosac_order="ratio"))


@pytest.mark.parametrize("order", ["decision", "mean"])
def test_the_prosac_post_step_samples_in_the_matchers_order(order, monkeypatch):
    import matchers.pruner as pruner_module
    seen = {}

    def filter_(x0, x1, method, threshold, confidence):
        seen["method"], seen["confidence"] = method, confidence
        return np.ones(len(x0), bool)

    monkeypatch.setattr(pruner_module, "ransac_filter", filter_)
    torch.manual_seed(0)
    model = matchers.get("lecot")({**untrained("lecot", PAPER), "ransac": "prosac", "decision": "logit",
                                   "logit_threshold": -10.0, "prosac_order": order}).eval()
    pruned = model.prune(torch.rand(1, 1, 64, 4) * 2 - 1)
    assert seen["method"] == "prosac" and pruned.inliers.all()
    np.testing.assert_array_equal(seen["confidence"], pruned.order[0].numpy())
    if order == "decision":
        torch.testing.assert_close(pruned.order, pruned.confidence)
    else:
        assert not torch.equal(pruned.order, pruned.confidence)


def test_matches_of_other_weights_are_never_reused(tmp_path):
    """The matches file's tag and provenance carry a digest of the weights, so replacing a checkpoint (or an
    updated bundled file) gives new matches, not the old ones."""
    import shutil

    from loc_pipeline.match import matcher_identity, matcher_tag
    from matchers.pruner import bundled_weights
    ckpt = tmp_path / "cne.pth"
    shutil.copy(bundled_weights("cne", "wide"), ckpt)
    conf = {"name": "cne", "weights": str(ckpt)}
    before, ident = matcher_tag(conf), matcher_identity(conf)
    assert len(ident["weights_sha256"]) == 16
    shutil.copy(bundled_weights("cne", "nn"), ckpt)
    assert matcher_tag(conf) != before and matcher_identity(conf) != ident
    assert matcher_tag({"name": "nearest_neighbor", "ratio_threshold": 0.8}) == matcher_tag(
        {"name": "nearest_neighbor", "ratio_threshold": 0.8, "distance_threshold": None, "do_mutual_check": True}), \
        "a tag is of the conf with its defaults filled in"
    assert "weights_sha256" not in matcher_identity({"name": "cne", "weights": "random"})
    assert matcher_tag({"name": "lecot"}) == matcher_tag({"name": "lecot", "decision": "residual_or_logit"})
    assert matcher_tag({"name": "lecot"}) != matcher_tag({"name": "lecot", "decision": "residual"})


def test_pruner_matches_record_the_candidate_rule(monkeypatch):
    """Matches a pruner made under another candidate rule get another file name, so they are never reused."""
    import matchers.candidates
    from loc_pipeline.match import matcher_identity, matcher_tag
    assert matcher_identity({"name": "lecot"})["candidates"] == matchers.candidates.CANDIDATE_RULE
    assert "candidates" not in matcher_identity({"name": "nearest_neighbor"})
    before = matcher_tag({"name": "lecot"}), matcher_tag({"name": "nearest_neighbor"})
    monkeypatch.setattr(matchers.candidates, "CANDIDATE_RULE", "another-rule")
    assert matcher_tag({"name": "lecot"}) != before[0]
    assert matcher_tag({"name": "nearest_neighbor"}) == before[1]


def test_a_worker_with_other_weights_refuses_to_match(tmp_path):
    from loc_pipeline.match import check_weights
    from loc_pipeline.match import matcher_identity
    conf = {"name": "cne", "weights": "bundled"}
    check_weights("cne", conf, matcher_identity(conf)["weights_sha256"])
    with pytest.raises(RuntimeError, match="cne.pth on this worker have digest .* the driver recorded 0000"):
        check_weights("cne", conf, "0000")
    check_weights("nearest_neighbor", {}, None)


def test_bundled_weights_follow_the_candidates():
    """``weights: bundled`` is the file of the conf's kind of candidates: <network>.pth for the wide ones (the
    default), <network>_ratio.pth for NN-ratio's matches, <network>_1nn.pth (LeCoT: its _ratio file) for every 1-NN
    match; each file records the kinds it is for."""
    from matchers.pruner import WEIGHTS_DIR, recorded_kinds
    expected = {"lecot": ("lecot.pth", "lecot_ratio.pth", "lecot_ratio.pth"),
                "oanet": ("oanet.pth", "oanet_ratio.pth", "oanet_1nn.pth"),
                "cne": ("cne.pth", "cne_ratio.pth", "cne_1nn.pth")}
    for name, files in expected.items():
        for suffix, file in zip(("", "-ratio", "-paper"), files):
            model = matchers.get(name)({k: v for k, v in PRESETS[name + suffix].items() if k != "name"})
            assert model.weights_path == str(WEIGHTS_DIR / file), (name + suffix, model.weights_path)
            kind = {"": "wide", "-ratio": "ratio-mutual", "-paper": "nn"}[suffix]
            assert kind in recorded_kinds(WEIGHTS_DIR / file), (file, kind)


@pytest.mark.parametrize("name", PRUNERS)
def test_candidates_without_bundled_weights_are_refused_naming_the_presets(name):
    from matchers.pruner import CandidatesMismatchError
    with pytest.raises(CandidatesMismatchError, match=rf"no bundled weights.*ratio_threshold 0.9.*{name}-ratio"):
        matchers.get(name)({"ratio_threshold": 0.9})


@pytest.mark.parametrize("name", PRUNERS)
def test_weights_trained_on_other_candidates_are_refused_naming_the_preset_that_fits(name, tmp_path):
    """The file of the -ratio preset under the default (wide) candidates is refused, never run: the message names
    the preset that fits the file."""
    import shutil

    from matchers.pruner import CandidatesMismatchError, bundled_weights
    ckpt = tmp_path / "model.pth"
    shutil.copy(bundled_weights(name, "ratio-mutual"), ckpt)
    with pytest.raises(CandidatesMismatchError, match=rf"ratio-mutual candidates.*--matcher {name}-ratio"):
        matchers.get(name)({"weights": str(ckpt)})
    model = matchers.get(name)({k: v for k, v in PRESETS[f"{name}-ratio"].items() if k != "name"}
                               | {"weights": str(ckpt)})
    assert model.weights_path == str(ckpt)


def test_side_cues_the_weights_do_not_have_are_refused_naming_the_preset():
    from matchers.pruner import SideMismatchError
    recorded = r"records side \['ratio', 'mutual', 'scale', 'orientation'\]"
    with pytest.raises(SideMismatchError, match=recorded + ".*--matcher oanet"):
        matchers.get("oanet")({"side": ["ratio"]})


def test_random_weights_with_a_fitted_order_are_refused():
    with pytest.raises(ConfigError, match="prosac_order 'fitted'.*random"):
        matchers.get("lecot")({"weights": "random"})


def test_official_lecot_weights_are_for_every_1nn_match():
    """The authors' LeCoT model saw every 1-NN match: the lecot-paper preset, not the wide candidates."""
    from matchers.pruner import CandidatesMismatchError, check_weights_candidates
    paper = {k: v for k, v in PRESETS["lecot-paper"].items() if k != "name"}
    check_weights_candidates("lecot", {**matchers.get("lecot").default_conf, **paper, "weights": "official"}, None)
    with pytest.raises(CandidatesMismatchError, match="--matcher lecot-paper"):
        check_weights_candidates("lecot", {**matchers.get("lecot").default_conf, "weights": "official"}, None)


def test_a_training_checkpoint_records_its_candidates_in_its_args(tmp_path):
    """A checkpoint of the trainer holds its candidates in ``args``: a conf of other candidates is refused."""
    import shutil

    from matchers.pruner import CandidatesMismatchError, bundled_weights, recorded_kinds
    state = torch.load(bundled_weights("oanet", "nn"), weights_only=True)["state_dict"]
    ckpt = tmp_path / "model_best.pth"
    torch.save({"state_dict": state, "args": {"candidates": "nn", "side": []}, "iteration": 1}, ckpt)
    assert recorded_kinds(ckpt) == ["nn"]
    with pytest.raises(CandidatesMismatchError, match="--matcher oanet-paper"):
        matchers.get("oanet")({"weights": str(ckpt)})
    torch.save({"state_dict": state, "meta": {"candidates": "every-match"}}, ckpt)
    with pytest.raises(CandidatesMismatchError, match="'every-match'"):
        recorded_kinds(ckpt)
    shutil.copy(bundled_weights("oanet", "nn"), ckpt)
    paper = {k: v for k, v in PRESETS["oanet-paper"].items() if k != "name"}
    assert matchers.get("oanet")({**paper, "weights": str(ckpt)}).weights_path == str(ckpt)
