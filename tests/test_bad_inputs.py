"""Bad input refused by name (the rows of the README's troubleshooting table not covered in test_cli)."""
import h5py
import numpy as np
import pycolmap
import pytest

from loc_pipeline import extract, match
from loc_pipeline.datasets import custom
from loc_pipeline.datasets.base import DatasetError
from loc_pipeline.formats.io import FormatError, list_h5_names, read_query_list, write_pairs


def features_file(path, names, n=40, nan_in=None):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for name in names:
            g = f.create_group(name)
            kp = rng.random((n, 2)).astype(np.float32) * 100
            if name == nan_in:
                kp[3, 0] = np.nan
            d = rng.normal(size=(16, n)).astype(np.float32)
            g["keypoints"] = kp
            g["descriptors"] = d / np.linalg.norm(d, axis=0)
            g["scores"] = np.ones(n, np.float32)
            g["image_size"] = np.array([100, 100])
    return path


def test_nan_keypoints_are_refused_naming_file_and_image(tmp_path):
    feats = features_file(tmp_path / "f.h5", ["a.jpg", "b.jpg"], nan_in="b.jpg")
    pairs = write_pairs(tmp_path / "p.txt", [("a.jpg", "b.jpg")])
    with pytest.raises(FormatError, match=r"f\.h5.*b\.jpg.*NaN"):
        match.main({"name": "nearest_neighbor"}, pairs, feats, tmp_path / "m.h5")


def test_duplicate_and_reversed_pairs_are_matched_once(tmp_path):
    feats = features_file(tmp_path / "f.h5", ["a.jpg", "b.jpg", "c.jpg"])
    pairs = write_pairs(tmp_path / "p.txt", [("a.jpg", "b.jpg"), ("b.jpg", "a.jpg"), ("a.jpg", "b.jpg"),
                                             ("a.jpg", "a.jpg"), ("b.jpg", "c.jpg")])
    out = match.main({"name": "nearest_neighbor"}, pairs, feats, tmp_path / "m.h5")
    assert list_h5_names(out) == ["a.jpg/b.jpg", "b.jpg/c.jpg"]


def test_zero_byte_and_truncated_images_are_named(tmp_path):
    (tmp_path / "zero.jpg").write_bytes(b"")
    (tmp_path / "cut.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"\x00" * 20)
    with pytest.raises(extract.ImageError, match="zero.jpg.*0 bytes"):
        extract.main({}, tmp_path, tmp_path / "f.h5", ["zero.jpg"])
    with pytest.raises(extract.ImageError, match="cut.jpg"):
        extract.main({}, tmp_path, tmp_path / "f.h5", ["cut.jpg"])
    import cv2
    ok, data = cv2.imencode(".jpg", (np.random.default_rng(0).random((200, 200)) * 255).astype(np.uint8))
    (tmp_path / "half.jpg").write_bytes(data.tobytes()[: len(data) * 2 // 3])
    with pytest.raises(extract.ImageError, match="half.jpg: truncated"):
        extract.main({}, tmp_path, tmp_path / "g.h5", ["half.jpg"])


def test_skip_unreadable_counts_and_keeps_going(tmp_path):
    import cv2
    (tmp_path / "zero.jpg").write_bytes(b"")
    cv2.imwrite(str(tmp_path / "ok.png"), (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8))
    out = extract.main({}, tmp_path, tmp_path / "f.h5", skip_unreadable=True)
    assert list_h5_names(out) == ["ok.png"]
    assert (tmp_path / "f_skipped.txt").read_text().split() == ["zero.jpg"]


def test_empty_query_list(tmp_path):
    path = tmp_path / "queries.txt"
    path.write_text("# nothing\n")
    with pytest.raises(FormatError, match="queries.txt.*empty"):
        read_query_list(path)


def test_reference_model_without_images(tmp_path):
    pycolmap.Reconstruction().write(str(tmp_path))
    queries = tmp_path / "q.txt"
    queries.write_text("q.jpg PINHOLE 100 100 50 50 50 50\n")
    with pytest.raises(DatasetError, match="no images"):
        custom.prepare(images=tmp_path, reference=tmp_path, queries=queries)
