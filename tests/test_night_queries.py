"""Night-like query twins (``--night-queries``) and the KITTI excerpts as a localization dataset."""
import json

import cv2
import numpy as np
import pytest

from loc_pipeline import localize
from loc_pipeline.datasets import kitti, night, strecha
from loc_pipeline.datasets.photometric import night_like, night_seed

from conftest import shared_path


def test_night_twins_have_the_day_camera_and_pose_and_rendered_pixels(tmp_path):
    scene = shared_path("data", "strecha", "Herz-Jesus-P8")
    split = strecha.prepare(scene, tmp_path / "derived", folds=4)[0]
    day = [q for q, _ in split.queries]
    twin = night.add_night_queries(split, tmp_path / "derived", seed=3)
    names = [night.night_name(q) for q in day]
    assert [q for q, _ in twin.queries] == day + names and names[0] == "night/" + day[0].replace(".jpg", "_night.jpg")
    assert all(twin.conditions[n] == "night" and twin.conditions[q] == "day" for q, n in zip(day, names))
    q, n = day[0], names[0]
    assert np.allclose(twin.gt[n].matrix(), split.gt[q].matrix())
    cams = dict(twin.queries)
    assert cams[n].params.tolist() == cams[q].params.tolist()
    root = twin.image_dir
    assert all((root / n).exists() for n in split.db_names + day)
    original = cv2.imread(str(scene / q), cv2.IMREAD_UNCHANGED)
    expected = cv2.imdecode(cv2.imencode(".jpg", night_like(original, night_seed(q, 3)),
                                         [cv2.IMWRITE_JPEG_QUALITY, 95])[1], cv2.IMREAD_UNCHANGED)
    rendered = cv2.imread(str(root / n), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(rendered, expected)
    assert rendered.mean() < 0.6 * original.mean()
    stamp = (root / n).stat().st_mtime_ns
    again = night.add_night_queries(split, tmp_path / "derived", seed=3)
    assert (again.image_dir / n).stat().st_mtime_ns == stamp
    assert not list(root.rglob("*.partial*"))


def test_night_queries_need_ground_truth_and_a_dataset_without_its_own_night(tmp_path, capsys):
    code = localize.main(["--dataset", "synthetic", "--night-queries", "1", "--outputs", str(tmp_path), "--no-report"])
    assert code == 2
    assert "--night-queries: not for dataset 'synthetic'" in capsys.readouterr().err
    scene = shared_path("data", "strecha", "Herz-Jesus-P8")
    split = strecha.prepare(scene, tmp_path / "derived", folds=4)[0]
    split.gt = None
    with pytest.raises(FileNotFoundError, match="no ground truth"):
        night.add_night_queries(split, tmp_path / "derived", seed=1)


def test_kitti_views_are_colmap_cameras_with_the_gps_ins_centres():
    seq = shared_path("data", "train", "kitti-2")
    views = kitti.load_views(seq)
    K, frames = kitti.read_excerpt(seq)
    assert len(views) == len(frames) == 51
    name, cam, pose = views[10]
    assert name == "image_l/000010.png" and (cam.width, cam.height) == (1241, 376)
    assert cam.params[2] == pytest.approx(K[0, 2] + 0.5)
    centre = -pose.rotation.matrix().T @ pose.translation
    assert np.allclose(centre, frames[10][1][:, 3])


def localize_kitti_with_night_queries(seq, out, loc_pairs=("--set", "pairs.loc.method=vlad")) -> dict:
    """The CLI on KITTI excerpt ``seq`` with night twins of its queries (3 folds); the pooled summary."""
    args = ["--dataset", "kitti", "--data-dir", str(seq), "--outputs", str(out), "--no-report", "--folds", "3",
            "--night-queries", "5", "--set", "extract.max_keypoints=1024",
            "--set", "pairs.db.method=poses", "--set", "pairs.db.num_matched=5",
            *loc_pairs, "--set", "pairs.loc.num_matched=5"]
    assert localize.main(args) == 0
    return json.loads((out / "manifest.json").read_text())["evaluation"]["summary"]["pooled"]


@pytest.mark.slow
def test_kitti_localization_with_night_queries(tmp_path):
    seq = shared_path("data", "train", "kitti-2")
    out = tmp_path / "kitti"
    summary = localize_kitti_with_night_queries(seq, out)
    assert summary["day"]["num_queries"] == summary["night"]["num_queries"] == 51
    assert summary["day"]["recall"][-1] >= 90.0
    assert (out / "derived" / "kitti-2" / "night-queries-s5" / "night" / "image_l" / "000000_night.png").exists()


def test_kitti_excerpt_localization_with_night_queries(tmp_path):
    """The same run on the first 12 frames of the excerpt, every query with every database image (the fast
    counterpart of the test above: VLAD's vocabulary alone takes seconds)."""
    full = shared_path("data", "train", "kitti-2")
    seq = tmp_path / "kitti-2"
    (seq / "image_l").mkdir(parents=True)
    for i in range(12):
        (seq / "image_l" / f"{i:06d}.png").symlink_to(full / "image_l" / f"{i:06d}.png")
    (seq / "poses.txt").write_text("".join(f"{line}\n" for line in (full / "poses.txt").read_text().splitlines()[:12]))
    (seq / "calib.txt").write_text((full / "calib.txt").read_text())
    out = tmp_path / "kitti"
    summary = localize_kitti_with_night_queries(seq, out, ("--set", "pairs.loc.method=exhaustive"))
    assert summary["day"]["num_queries"] == summary["night"]["num_queries"] == 12
    assert summary["day"]["recall"][-1] >= 90.0
    assert (out / "derived" / "kitti-2" / "night-queries-s5" / "night" / "image_l" / "000000_night.png").exists()


def test_kitti_bad_pose_line_is_named(tmp_path):
    (tmp_path / "image_l").mkdir()
    cv2.imwrite(str(tmp_path / "image_l" / "000000.png"), np.zeros((8, 8), np.uint8))
    (tmp_path / "calib.txt").write_text(" ".join(["1"] * 12) + "\n")
    (tmp_path / "poses.txt").write_text(" ".join(["0"] * 12) + "\n1 2 3\n")
    with pytest.raises(FileNotFoundError, match=r"poses.txt line 2: expected 12 numbers, got 3"):
        kitti.read_excerpt(tmp_path)
    (tmp_path / "calib.txt").unlink()
    with pytest.raises(FileNotFoundError, match="no calib.txt"):
        kitti.load_views(tmp_path)
