"""SIFT extraction: hloc's features layout and the pixel-centre convention."""
import cv2
import numpy as np

from loc_pipeline import extract
from loc_pipeline.formats.io import read_features


def blob_image(centres, sigma=3.0, shape=(120, 160)):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    img = sum(np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma ** 2)) for cx, cy in centres)
    return (img / img.max() * 255).astype(np.uint8)


def test_keypoint_of_a_blob_is_at_its_centre_in_hloc_convention():
    feats = extract.sift_features(blob_image([(50.0, 40.0)]), {**extract.DEFAULT_CONF, "contrast_threshold": 0.005})
    best = feats["keypoints"][np.argmax(feats["scores"])]
    np.testing.assert_allclose(best, [50.0, 40.0], atol=0.05)


def test_resized_image_keypoints_in_original_pixels(tmp_path):
    big = blob_image([(200.0, 160.0)], sigma=8.0, shape=(480, 640))
    cv2.imwrite(str(tmp_path / "big.png"), big)
    conf = {**extract.DEFAULT_CONF, "contrast_threshold": 0.005, "resize_max": 320}
    feats = extract.extract_image(tmp_path / "big.png", conf)
    best = feats["keypoints"][np.argmax(feats["scores"])]
    np.testing.assert_allclose(best, [200.0, 160.0], atol=0.3)
    assert feats["keypoints"].dtype == np.float32
    assert list(feats["image_size"]) == [640, 480]


def test_features_file_layout_and_rootsift(tmp_path):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (5, 5), 1.5)
    (tmp_path / "db").mkdir()
    cv2.imwrite(str(tmp_path / "db" / "a.png"), img)
    path = extract.main({"max_keypoints": 300}, tmp_path, tmp_path / "feats.h5")
    f = read_features(path, "db/a.png")
    n = len(f["keypoints"])
    assert 0 < n <= 300
    assert f["keypoints"].shape == (n, 2) and f["descriptors"].shape == (128, n)
    assert f["scores"].shape == (n,) and list(f["image_size"]) == [320, 240]
    np.testing.assert_allclose(np.linalg.norm(f["descriptors"], axis=0), 1.0, atol=1e-5)
    assert (f["descriptors"] >= 0).all()


def test_image_without_keypoints_gives_empty_arrays(tmp_path):
    (tmp_path / "flat.png").write_bytes(cv2.imencode(".png", np.full((100, 100), 128, np.uint8))[1].tobytes())
    f = extract.extract_image(tmp_path / "flat.png", extract.DEFAULT_CONF)
    assert f["keypoints"].shape == (0, 2) and f["descriptors"].shape == (128, 0)


def test_images_extracted_in_parallel_give_the_file_one_thread_gives(tmp_path, monkeypatch):
    """Several threads, the same features in the same order; an unreadable image in the middle is skipped in its
    turn, or stops the stage in its turn."""
    rng = np.random.default_rng(1)
    for k in range(5):
        img = cv2.GaussianBlur((rng.random((200, 260)) * 255).astype(np.uint8), (5, 5), 1.2)
        cv2.imwrite(str(tmp_path / f"{k}.png"), img)
    (tmp_path / "2.png").write_bytes(b"not an image")
    names = [f"{k}.png" for k in range(5)]
    runs = {}
    for threads in (1, 3):
        monkeypatch.setattr(extract, "cpu_threads", lambda: threads)
        out = extract.main({"max_keypoints": 200}, tmp_path, tmp_path / f"t{threads}.h5", names, skip_unreadable=True)
        runs[threads] = {n: read_features(out, n) for n in names if n != "2.png"}
        assert (tmp_path / f"t{threads}_skipped.txt").read_text().split() == ["2.png"]
    for name, feats in runs[1].items():
        for key, value in feats.items():
            np.testing.assert_array_equal(value, runs[3][name][key], err_msg=f"{name}: {key}")
    monkeypatch.setattr(extract, "cpu_threads", lambda: 3)
    import pytest
    from loc_pipeline.formats.images import ImageError
    with pytest.raises(ImageError, match="2.png"):
        extract.main({"max_keypoints": 200}, tmp_path, tmp_path / "stops.h5", names)
