"""hloc file formats: key names, pair lookup in all four key forms, text round trips, provenance."""
import h5py
import numpy as np
import pycolmap
import pytest

from loc_pipeline.formats import io


def test_names_to_pair_matches_hloc():
    assert io.names_to_pair("query/night/a.jpg", "db/1.jpg") == "query-night-a.jpg/db-1.jpg"
    assert io.names_to_pair_old("db/1.jpg", "db/2.jpg") == "db-1.jpg_db-2.jpg"


@pytest.mark.parametrize("key_fn,reverse", [
    (lambda a, b: io.names_to_pair(a, b), False), (lambda a, b: io.names_to_pair(b, a), True),
    (lambda a, b: io.names_to_pair_old(a, b), False), (lambda a, b: io.names_to_pair_old(b, a), True)])
def test_get_matches_reads_all_four_key_forms(tmp_path, key_fn, reverse):
    path = tmp_path / "m.h5"
    stored = np.array([2, -1, 0], dtype=np.int16)
    with h5py.File(path, "w") as f:
        g = f.create_group(key_fn("db/a.jpg", "db/b.jpg"))
        g.create_dataset("matches0", data=stored)
        g.create_dataset("matching_scores0", data=np.array([0.9, 0.0, 0.5], np.float16))
    m, s = io.get_matches(path, "db/a.jpg", "db/b.jpg")
    expected = np.array([[0, 2], [2, 0]])
    np.testing.assert_array_equal(m, np.flip(expected, 1) if reverse else expected)
    np.testing.assert_allclose(s, [0.9, 0.5], atol=1e-3)


def test_missing_pair_names_both_images(tmp_path):
    path = tmp_path / "m.h5"
    h5py.File(path, "w").close()
    with pytest.raises(KeyError, match="db/x.jpg"):
        io.get_matches(path, "db/x.jpg", "db/y.jpg")


def test_truncated_h5_gives_format_error(tmp_path):
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("db/a.jpg/keypoints", data=np.zeros((10, 2)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(io.FormatError, match="features.h5"):
        io.list_h5_names(path)


def test_pairs_round_trip_and_bad_line(tmp_path):
    pairs = [("q/a.jpg", "db/1.jpg"), ("q/a.jpg", "db/2.jpg")]
    path = io.write_pairs(tmp_path / "pairs.txt", pairs)
    assert io.read_pairs(path) == pairs
    assert io.parse_retrieval(path) == {"q/a.jpg": ["db/1.jpg", "db/2.jpg"]}
    path.write_text("q/a.jpg db/1.jpg\nlonely\n")
    with pytest.raises(io.FormatError, match="pairs.txt:2"):
        io.read_pairs(path)


def test_query_list_round_trip(tmp_path):
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=1600, height=1200, params=[1469.2, 800, 600, -0.0353019])
    path = io.write_query_list(tmp_path / "q.txt", [("query/day/a.jpg", cam)])
    (name, back), = io.read_query_list(path)
    assert name == "query/day/a.jpg" and back.model.name == "SIMPLE_RADIAL"
    assert (back.width, back.height) == (1600, 1200)
    np.testing.assert_allclose(back.params, cam.params)
    path.write_text("query/day/a.jpg SIMPLE_RADIAL 1600\n")
    with pytest.raises(io.FormatError, match="q.txt:1"):
        io.read_query_list(path)


def test_poses_round_trip_uses_wxyz_world_to_camera(tmp_path):
    q_xyzw = np.array([0.1, -0.2, 0.3, 0.9])
    q_xyzw /= np.linalg.norm(q_xyzw)
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(q_xyzw), np.array([1.0, -2.0, 3.5]))
    path = io.write_poses(tmp_path / "results.txt", {"query/day/a.jpg": pose})
    line = path.read_text().split()
    assert line[0] == "a.jpg"
    np.testing.assert_allclose([float(x) for x in line[1:5]], [q_xyzw[3], *q_xyzw[:3]])
    back = io.read_poses(path)["a.jpg"]
    np.testing.assert_allclose(back.rotation.matrix(), pose.rotation.matrix(), atol=1e-12)
    np.testing.assert_allclose(back.translation, pose.translation)


def test_provenance_mismatch_names_the_key(tmp_path):
    from loc_pipeline.formats.h5store import H5Writer
    path = tmp_path / "f.h5"
    w = H5Writer(path, {"extract": {"max_keypoints": 100}}, "features")
    w.add("db/a.jpg", {"keypoints": np.zeros((1, 2))})
    w.finalize()
    with pytest.raises(io.FormatError, match="extract.max_keypoints"):
        H5Writer(path, {"extract": {"max_keypoints": 200}}, "features")
