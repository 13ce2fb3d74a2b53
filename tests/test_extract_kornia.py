"""Kornia SIFT backend: same features.h5 layout as extract.py, on one small real image (and a pixel-exact blob)."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from loc_pipeline import extract_kornia
from loc_pipeline.formats.io import list_h5_names

from conftest import shared_path

torch.set_num_threads(2)


def test_layout_on_a_real_image(tmp_path):
    image_dir = shared_path("data", "aachen_sample", "images_upright")
    name = "db/1045.jpg"
    conf = {"max_keypoints": 512, "resize_max": 320}
    out = extract_kornia.main(conf, image_dir, tmp_path / "feats.h5", [name], device="cpu")
    assert list_h5_names(out) == [name]
    with h5py.File(out, "r") as f:
        g = f[name]
        assert set(g.keys()) == {"keypoints", "descriptors", "scores", "scales", "oris", "image_size"}
        kp, desc = g["keypoints"][()], g["descriptors"][()]
        n = len(kp)
        assert kp.dtype == np.float32 and kp.shape == (n, 2)
        assert desc.dtype == np.float32 and desc.shape == (128, n)
        assert g["scores"].shape == g["scales"].shape == g["oris"].shape == (n,)
        assert g["image_size"][()].tolist() == [1600, 1067] and g["image_size"].dtype == np.int64
        assert g["keypoints"].attrs["uncertainty"] == 1.0
        assert 200 <= n <= 512, n
        assert kp[:, 0].min() >= -0.5 and kp[:, 0].max() <= 1599.5
        assert kp[:, 1].min() >= -0.5 and kp[:, 1].max() <= 1066.5
        assert np.allclose(np.linalg.norm(desc, axis=0), 1, atol=1e-4) and desc.min() >= 0
        assert np.all(np.diff(g["scores"][()]) <= 0)
        assert np.all((g["oris"][()] >= 0) & (g["oris"][()] < 360)) and g["scales"][()].min() > 0
    again = extract_kornia.main(conf, image_dir, out, [name], device="cpu")
    assert again == out


def test_blob_centre_in_hloc_convention():
    """A Gaussian blob centred on pixel (50, 40) is reported at (50, 40): (0, 0) = centre of the top-left pixel."""
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float64)
    img = 50 + 180 * np.exp(-((xx - 50) ** 2 + (yy - 40) ** 2) / (2 * 3.0 ** 2))
    sift = extract_kornia.KorniaSIFT({**extract_kornia.extract.DEFAULT_CONF, "max_keypoints": 4}, torch.device("cpu"))
    feats = sift(np.round(img).astype(np.uint8))
    assert np.abs(feats["keypoints"][0] - [50.0, 40.0]).max() < 0.05
    assert feats["scales"][0] == pytest.approx(2 * 3.0 * 0.9, rel=0.2)


def test_cuda_request_without_gpu():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(ValueError, match="no CUDA GPU"):
        extract_kornia.resolve_device("cuda")
