"""AdaLAM as a registry matcher: real matches on a Strecha pair, its conf and preset, features without scales or
orientations (the dump evaluation: experiments/tests/test_adalam_eval.py)."""
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import matchers
from loc_pipeline import config, extract, match
from loc_pipeline.formats.io import names_to_pair
from matchers.adalam import KORNIA_KEYS, AdaLAM, MissingGeometryError
from matchers.base import ConfigError
from matchers.candidates import nearest_neighbors

from conftest import FOUNTAIN_PAIR as PAIR

AACHEN = Path(__file__).resolve().parents[1] / "configs" / "aachen"


def epipolar_error(cams, k0: np.ndarray, k1: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance (px) of hloc-convention keypoints under the GT cameras."""
    (cam0, pose0), (cam1, pose1) = cams
    rel = pose1 * pose0.inverse()
    R, t = rel.rotation.matrix(), rel.translation
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    K0, K1 = cam0.calibration_matrix(), cam1.calibration_matrix()
    F = np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)
    h0 = np.c_[k0 + 0.5, np.ones(len(k0))]
    h1 = np.c_[k1 + 0.5, np.ones(len(k1))]
    l1, l0 = h0 @ F.T, h1 @ F
    d = np.abs(np.sum(h1 * l1, 1))
    return 0.5 * (d / np.hypot(l1[:, 0], l1[:, 1]) + d / np.hypot(l0[:, 0], l0[:, 1]))


def kept(out) -> tuple[np.ndarray, np.ndarray]:
    m = out["matches0"][0].numpy()
    return np.nonzero(m > -1)[0], m[m > -1]


def test_adalam_matches_agree_with_the_gt_epipolar_geometry(fountain):
    data, cams = fountain["data"], fountain["cams"]
    out = AdaLAM()(data)
    i0, i1 = kept(out)
    err = epipolar_error(cams, data["keypoints0"][0].numpy()[i0], data["keypoints1"][0].numpy()[i1])
    assert 500 < len(i0) < 4096, len(i0)
    assert np.mean(err < 4.0) > 0.95, np.mean(err < 4.0)
    scores = out["matching_scores0"][0].numpy()
    assert (scores[i0] > 0).all() and (scores[i0] <= 1).all() and (np.delete(scores, i0) == 0).all()
    nn = matchers.get("nearest_neighbor")(config.matcher_conf("NN-ratio"))(data)
    n0, n1 = kept(nn)
    err_nn = epipolar_error(cams, data["keypoints0"][0].numpy()[n0], data["keypoints1"][0].numpy()[n1])
    assert np.mean(err < 4.0) >= np.mean(err_nn < 4.0) - 0.02  # 0.984 and 0.987 measured
    assert np.sum(err < 4.0) > 1.1 * np.sum(err_nn < 4.0)  # 1513 and 1221 correct matches measured


def test_adalam_is_deterministic_and_batches(fountain):
    data = fountain["data"]
    model = AdaLAM()
    first, second = model(data), model(data)
    assert torch.equal(first["matches0"], second["matches0"])
    batched = model(match.collate([data, data]))
    assert torch.equal(batched["matches0"][1], first["matches0"][0])


def test_features_without_scales_or_orientations_are_refused_by_name(fountain):
    data = {k: v for k, v in fountain["data"].items() if k not in ("scales0", "scales1")}
    with pytest.raises(MissingGeometryError, match="'scales0'.*scale_rate_threshold: null"):
        AdaLAM()(data)
    data = {k: v for k, v in data.items() if k not in ("oris0", "oris1")}
    with pytest.raises(MissingGeometryError, match="oris0.*orientation_difference_threshold"):
        AdaLAM({"scale_rate_threshold": None})(data)
    out = AdaLAM({"scale_rate_threshold": None, "orientation_difference_threshold": None})(data)
    assert (out["matches0"] > -1).sum() > 100


def test_match_stage_runs_adalam_and_names_the_missing_key(fountain, tmp_path):
    features = tmp_path / "features.h5"
    extract.main(dict(extract.DEFAULT_CONF), fountain["scene"] / "images", features, image_list=list(PAIR))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(" ".join(PAIR) + "\n")
    out = match.main(config.matcher_conf("AdaLAM"), pairs, features, tmp_path / "m.h5")
    with h5py.File(out) as f:
        stored = f[names_to_pair(*PAIR)]["matches0"][()]
    assert np.array_equal(stored, AdaLAM()(fountain["data"])["matches0"][0].numpy())
    with h5py.File(features, "a") as f:
        for name in PAIR:
            del f[name]["scales"]
    with pytest.raises(MissingGeometryError, match="scales"):
        match.main(config.matcher_conf("AdaLAM"), pairs, features, tmp_path / "m2.h5")


def random_pair(n0: int, n1: int) -> dict:
    g = torch.Generator().manual_seed(0)
    return {f"{k}{i}": v for i, n in enumerate((n0, n1)) for k, v in {
        "keypoints": torch.rand(1, n, 2, generator=g) * 400,
        "descriptors": torch.nn.functional.normalize(torch.randn(1, 128, n, generator=g), dim=1),
        "scales": torch.rand(1, n, generator=g) * 5 + 1, "oris": torch.rand(1, n, generator=g) * 360,
        "image_size": torch.tensor([[640.0, 480.0]])}.items()}


def test_a_pair_without_seeds_has_no_matches_unless_kornias_fallback_is_asked_for():
    data = random_pair(400, 400)
    assert (AdaLAM()(data)["matches0"] == -1).all()
    out = AdaLAM({"no_seed_fallback": True})(data)
    cands = nearest_neighbors(data["descriptors0"], data["descriptors1"])
    sq = cands.sq_dist0[0]
    expected = torch.where(sq[:, 0] <= 0.95 * sq[:, 1], cands.matches0[0], -1)
    assert (expected > -1).sum() > 50
    assert torch.equal(out["matches0"][0], expected)


def test_a_real_pair_is_the_same_with_or_without_the_fallback(fountain):
    assert torch.equal(AdaLAM()(fountain["data"])["matches0"],
                       AdaLAM({"no_seed_fallback": True})(fountain["data"])["matches0"])


@pytest.mark.parametrize("n0", [0, 1, 5])
def test_small_inputs_give_valid_outputs(n0):
    data = random_pair(n0, 50)
    out = AdaLAM()(data)
    assert out["matches0"].shape == (1, n0) and out["matches0"].dtype == torch.long
    assert ((out["matches0"] >= -1) & (out["matches0"] < 50)).all()
    if n0 < 2:
        assert (out["matches0"] == -1).all()


def test_defaults_are_kornias_and_bad_values_are_refused():
    from kornia.feature.adalam import get_adalam_default_config
    kornia = get_adalam_default_config()
    assert AdaLAM.default_conf == {**{k: kornia[k] for k in KORNIA_KEYS}, "no_seed_fallback": False}
    assert set(kornia) - set(KORNIA_KEYS) == {"device"}
    for bad in ({"min_inliers": 0}, {"refit": 1}, {"area_ratio": None}, {"ransac_iters": 1.5},
                {"min_confidence": "high"}, {"no_seed_fallback": "yes"}):
        with pytest.raises(ConfigError, match=f"adalam.{next(iter(bad))}"):
            AdaLAM(bad)
    with pytest.raises(ConfigError, match="valid keys"):
        AdaLAM({"ratio_threshold": 0.8})


def test_registry_preset_alias_and_aachen_config():
    assert matchers.get("adalam") is AdaLAM
    section = {"name": "adalam", **AdaLAM.default_conf}
    assert config.load(None, [], matcher="AdaLAM")["matcher"] == section
    assert config.load(None, [], matcher="adalam")["matcher"] == section
    conf = config.load(AACHEN / "sift_adalam.yaml")
    assert conf == config.load(AACHEN / "base.yaml", [], matcher="AdaLAM")
    assert conf["matcher"] == section and conf["dataset"] == "aachen"
