"""Evaluation maths against hand computations."""
import numpy as np
import pycolmap

from loc_pipeline import evaluate


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def pose(R, center):
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ np.asarray(center, float))


def test_pose_errors_hand_computed():
    gt = pose(np.eye(3), [0, 0, 0])
    est = pose(rot_z(3.0), [0.3, 0.4, 0.0])
    t, r = evaluate.pose_errors(gt, est)
    assert abs(t - 0.5) < 1e-12 and abs(r - 3.0) < 1e-9
    assert evaluate.pose_errors(gt, None) == (float("inf"), 180.0)


def test_recall_per_condition_and_failed_queries():
    gt = {f"q{i}.jpg": pose(np.eye(3), [i, 0, 0]) for i in range(4)}
    results = {"q0.jpg": pose(np.eye(3), [0.1, 0, 0]),
               "q1.jpg": pose(rot_z(4.0), [1.3, 0, 0]),
               "q2.jpg": pose(np.eye(3), [2 + 4.0, 0, 0])}
    conditions = {"q0.jpg": "day", "q1.jpg": "day", "q2.jpg": "night", "q3.jpg": "night"}
    ev = evaluate.evaluate(results, gt, conditions, [(0.25, 2), (0.5, 5), (5, 10)])
    s = ev["summary"]
    assert s["day"]["recall"] == [50.0, 100.0, 100.0]
    assert s["night"]["recall"] == [0.0, 0.0, 50.0]
    assert s["all"]["recall"] == [25.0, 50.0, 75.0]
    assert s["night"]["num_localized"] == 1
    assert ev["per_query"]["q3.jpg"] == (float("inf"), 180.0)


def test_paper_thresholds_option():
    assert evaluate.resolve_thresholds("paper", [])[-1] == (1.0, 10.0)
    assert evaluate.resolve_thresholds(None, [(1, 2)]) == [(1, 2)]


def test_shared_basenames_are_written_whole_and_never_credited_to_each_other(tmp_path):
    from loc_pipeline.formats.io import read_poses, write_poses
    a, b = pose(np.eye(3), [0, 0, 0]), pose(rot_z(90.0), [5, 0, 0])
    path = write_poses(tmp_path / "results.txt", {"images/0.jpg": a, "night/images/0.jpg": b})
    assert set(read_poses(path)) == {"images/0.jpg", "night/images/0.jpg"}
    assert set(read_poses(write_poses(tmp_path / "r2.txt", {"images/0.jpg": a}))) == {"0.jpg"}
    gt = {"images/0.jpg": a, "night/images/0.jpg": b}
    out = evaluate.evaluate({"0.jpg": a}, gt, {}, [(0.25, 2.0)])
    assert out["per_query"]["night/images/0.jpg"] == (float("inf"), 180.0)
    assert out["per_query"]["images/0.jpg"] == (float("inf"), 180.0)
    assert evaluate.evaluate({"0.jpg": a}, {"images/0.jpg": a}, {}, [(0.25, 2.0)])["per_query"]["images/0.jpg"][0] == 0
