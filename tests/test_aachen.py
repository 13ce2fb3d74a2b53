"""Aachen Day-Night: NVM / Bundler / query-list parsers on the real sample files, the NVM → COLMAP conversion
against a hand computation, prepare() + submission on the sample, and prepare() on an Aachen-shaped tree
built from the embedded synthetic scene (with GT)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from loc_pipeline import submission
from loc_pipeline.datasets import aachen, layout, nvm
from loc_pipeline.datasets.base import AACHEN_THRESHOLDS, DatasetError
from loc_pipeline.formats.io import read_pairs, read_poses

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT.parent / "shared" / "data" / "aachen_sample"

QUERIES = ["query/day/nexus4/IMG_20140520_182846.jpg", "query/day/nexus4/IMG_20140520_211432.jpg",
           "query/day/milestone/2011-12-17_14-28-15_257.jpg", "query/day/milestone/2011-12-17_14-50-43_241.jpg"]

# db/1045.jpg, NVM line: focal 1084.59, q = (qw, qx, qy, qz) = (-0.0305504, -0.212047, 0.12058, 0.969311)
# (norm 1.0000003, normalised first), centre C = (738.038, -6.17486, -41.8371), radial 0.0810989.
# R = [[1-2(y²+z²), 2(xy-wz), 2(xz+wy)], [2(xy+wz), 1-2(x²+z²), 2(yz-wx)], [2(xz-wy), 2(yz+wx), 1-2(x²+y²)]]:
R_1045 = np.array([[-0.908205542, 0.008088418, -0.418446259],
                   [-0.110362865, -0.969054292, 0.220802665],
                   [-0.403711199, 0.246715132, 0.880993139]])
C_1045 = np.array([738.038, -6.17486, -41.8371])
# t = −R·C: −(−0.908205542·738.038 + 0.008088418·(−6.17486) − 0.418446259·(−41.8371)) = 652.833568, etc.
T_1045 = np.array([652.833568, 84.705957, 336.335836])


@pytest.fixture
def sample() -> Path:
    if not SAMPLE.exists():
        pytest.skip(f"{SAMPLE} not found: these tests need the project's ../shared/data/aachen_sample folder")
    return SAMPLE


def test_read_nvm(sample):
    (model,) = nvm.read_nvm(sample / "3D-models/aachen_cvpr2018_db.nvm")
    assert model.names == ["db/1045.jpg", "db/4446.jpg", "db/1135.jpg"]
    cam = model.cameras[0]
    assert cam.focal == 1084.59 and cam.radial == pytest.approx(0.0810989)
    assert np.allclose(cam.center, C_1045) and np.linalg.norm(cam.qvec) == pytest.approx(1.0)
    assert model.xyz.shape == (5, 3) and model.rgb[0].tolist() == [64, 57, 51]
    assert len(model.obs_point) == 4 + 4 + 3 + 3 + 13
    first = model.obs_point == 0
    assert model.obs_image[first].tolist() == [1, 0, 0, 0]
    assert model.obs_feature[first].tolist() == [333, 3358, 630, 96]
    assert np.allclose(model.obs_xy[first][0], [980.898, 247.696])
    assert model.covisibility().tolist() == [[0, 3, 0], [3, 0, 0], [0, 0, 0]]
    assert model.covisibility_pairs(20) == [("db/1045.jpg", "db/4446.jpg"), ("db/4446.jpg", "db/1045.jpg")]
    (cameras_only,) = nvm.read_nvm(sample / "3D-models/aachen_cvpr2018_db.nvm", with_points=False)
    assert cameras_only.names == model.names and len(cameras_only.xyz) == 0


def test_read_nvm_two_models_and_roundtrip(sample, tmp_path):
    models = nvm.read_nvm(sample / "3D-models/aachen_two_parts.nvm")
    assert [(m.names, len(m.xyz)) for m in models] == [(["db/1045.jpg", "db/4446.jpg"], 3), (["db/1135.jpg"], 2)]
    again = nvm.read_nvm(nvm.write_nvm(tmp_path / "x.nvm", models))
    for a, b in zip(models, again):
        assert a.names == b.names and np.allclose(a.xyz, b.xyz) and np.array_equal(a.obs_feature, b.obs_feature)
        assert np.allclose([c.qvec for c in a.cameras], [c.qvec for c in b.cameras])
    out = nvm.nvm_to_colmap(sample / "3D-models/aachen_two_parts.nvm", None, sample / "images_upright",
                            tmp_path / "second", model_index=1)
    assert [im.name for im in pycolmap.Reconstruction(str(out)).images.values()] == ["db/1135.jpg"]


def test_nvm_errors(tmp_path):
    (tmp_path / "bad.nvm").write_text("NVM_V3\n\n1\ndb/a.jpg 1000 1 0 0\n")
    with pytest.raises(ValueError, match=r"bad\.nvm:4: expected 'name focal qw qx qy qz cx cy cz radial 0'"):
        nvm.read_nvm(tmp_path / "bad.nvm")
    (tmp_path / "pts.nvm").write_text("NVM_V3\n\n1\ndb/a.jpg 1000 1 0 0 0 0 0 0 0 0\n\n1\n1 2 3 0 0 0 2 0 5 1 1\n")
    with pytest.raises(ValueError, match=r"pts\.nvm:7: expected 'x y z r g b n'"):
        nvm.read_nvm(tmp_path / "pts.nvm")
    (tmp_path / "no.nvm").write_text("ply\n")
    with pytest.raises(ValueError, match="not an NVM file"):
        nvm.read_nvm(tmp_path / "no.nvm")


def test_converted_pose_matches_hand_computation(sample, tmp_path):
    out = nvm.nvm_to_colmap(sample / "3D-models/aachen_cvpr2018_db.nvm", None, sample / "images_upright",
                            tmp_path / "ref")
    rec = pycolmap.Reconstruction(str(out))
    by_name = {im.name: im for im in rec.images.values()}
    assert [by_name[n].image_id for n in ("db/1045.jpg", "db/4446.jpg", "db/1135.jpg")] == [1, 2, 3]
    pose = by_name["db/1045.jpg"].cam_from_world()
    assert np.allclose(pose.rotation.matrix(), R_1045, atol=1e-8)
    assert np.allclose(pose.translation, T_1045, atol=1e-5)
    assert np.allclose(pose.inverse().translation, C_1045, atol=1e-6)
    assert rec.num_points3D() == 5 and by_name["db/1045.jpg"].num_points3D == 7
    cameras, _ = nvm.read_bundler(sample / "3D-models/aachen_cvpr2018_db.out",
                                  sample / "3D-models/aachen_cvpr2018_db.list.txt")
    # the sample's .out holds the same cameras in a world with y and z negated (its points show it too)
    D = np.diag([1.0, -1.0, -1.0])
    for cam in cameras:
        ref = by_name[cam.name].cam_from_world()
        assert np.allclose(cam.cam_from_world.rotation.matrix(), ref.rotation.matrix() @ D, atol=1e-6)
        assert np.allclose(cam.cam_from_world.translation, ref.translation, atol=1e-4)


def test_intrinsics_fallback_and_file(sample, tmp_path):
    out = nvm.nvm_to_colmap(sample / "3D-models/aachen_cvpr2018_db.nvm", None, sample / "images_upright",
                            tmp_path / "fallback")
    rec = pycolmap.Reconstruction(str(out))
    cams = {im.name: rec.cameras[im.camera_id] for im in rec.images.values()}
    c = cams["db/1045.jpg"]
    assert (c.model.name, c.width, c.height) == ("SIMPLE_RADIAL", 1600, 1067)
    assert np.allclose(c.params, [1084.59, 800.0, 533.5, -0.0810989])
    c = cams["db/4446.jpg"]
    assert (c.width, c.height) == (1200, 1600) and np.allclose(c.params, [1556.98, 600.0, 800.0, -0.086426])
    intrinsics = tmp_path / "database_intrinsics.txt"
    intrinsics.write_text("db/1045.jpg SIMPLE_RADIAL 1600 1067 1084.59 800 533.5 -0.0811\n"
                          "db/4446.jpg PINHOLE 1200 1600 1556 1557 601 799\n")
    rec = pycolmap.Reconstruction(str(nvm.nvm_to_colmap(sample / "3D-models/aachen_cvpr2018_db.nvm", intrinsics,
                                                        sample / "images_upright", tmp_path / "listed")))
    cams = {im.name: rec.cameras[im.camera_id] for im in rec.images.values()}
    assert cams["db/4446.jpg"].model.name == "PINHOLE" and np.allclose(cams["db/4446.jpg"].params,
                                                                       [1556, 1557, 601, 799])
    assert np.allclose(cams["db/1135.jpg"].params, [1103.4, 800.0, 533.5, -0.0794687])
    with pytest.raises(DatasetError, match=r"nowhere/db/1045\.jpg: image not found"):
        nvm.nvm_to_colmap(sample / "3D-models/aachen_cvpr2018_db.nvm", None, tmp_path / "nowhere", tmp_path / "x")


def test_query_lists(sample):
    queries, conditions = layout.read_queries(sample)
    assert [q for q, _ in queries] == QUERIES and set(conditions.values()) == {"day"}
    cam = dict(queries)[QUERIES[0]]
    assert (cam.model.name, cam.width, cam.height) == ("SIMPLE_RADIAL", 1600, 1200)
    assert np.allclose(cam.params, [1469.2, 800, 600, -0.0353019])
    cam = dict(queries)[QUERIES[3]]
    assert (cam.width, cam.height) == (768, 1024) and np.allclose(cam.params, [971.838, 384, 512, -0.00177789])
    plain = (sample / "queries/day_time_queries_without_intrinsics.txt").read_text().split()
    assert plain == QUERIES


def test_prepare_sample_and_submission(sample, tmp_path):
    (split,) = aachen.prepare("aachen", sample, tmp_path / "derived")
    assert split.name == "aachen" and split.image_dir == sample / "images_upright"
    assert split.db_names == ["db/1045.jpg", "db/1135.jpg", "db/4446.jpg"]
    assert [q for q, _ in split.queries] == QUERIES and split.gt is None
    assert tuple(split.thresholds) == AACHEN_THRESHOLDS
    assert split.pairs_db is None and split.pairs_loc is None, "3 db images: exhaustive pairs (the config's auto)"
    message = split.extra["no_gt_message"]
    assert all(s in message for s in ("withheld", "visuallocalization.net", "--submission", "private"))
    assert set(split.intrinsics()) == set(split.db_names) | set(QUERIES)
    again = aachen.prepare("aachen", sample, tmp_path / "derived")[0]
    assert again.reference_model == split.reference_model

    results = tmp_path / "results.txt"
    results.write_text("IMG_20140520_211432.jpg 0.5 0.5 0.5 0.5 1 2 3\nnot_a_query.jpg 1 0 0 0 0 0 0\n")
    info = submission.write_submission(tmp_path / "out.txt", split, results)
    assert info == {"num_queries": 4, "num_localized": 1, "num_fallback": 3, "path": str(tmp_path / "out.txt")}
    lines = (tmp_path / "out.txt").read_text().splitlines()
    assert [line.split()[0] for line in lines] == [q.split("/")[-1] for q in QUERIES]
    for line in lines:
        parts = line.split()
        assert len(parts) == 8 and np.linalg.norm(np.array(parts[1:5], float)) == pytest.approx(1.0)
    assert lines[0].split()[1:] == ["1.0", "0.0", "0.0", "0.0", "0.0", "0.0", "0.0"]
    assert np.allclose(np.array(lines[1].split()[1:], float), [0.5, 0.5, 0.5, 0.5, 1, 2, 3])
    poses = read_poses(tmp_path / "out.txt")
    assert len(poses) == 4

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{q} db/1045.jpg\n" for q in QUERIES))
    submission.write_submission(tmp_path / "out2.txt", split, results, fallback="retrieval", pairs=pairs)
    first = read_poses(tmp_path / "out2.txt")[QUERIES[0].split("/")[-1]]
    ref = {im.name: im for im in pycolmap.Reconstruction(str(split.reference_model)).images.values()}
    assert np.allclose(first.translation, ref["db/1045.jpg"].cam_from_world().translation)
    with pytest.raises(ValueError, match="fallback must be one of"):
        submission.write_submission(tmp_path / "o.txt", split, results, fallback="zero")
    with pytest.raises(FileNotFoundError, match="results file not found"):
        submission.write_submission(tmp_path / "o.txt", split, tmp_path / "none.txt")


def test_prepare_options_and_errors(sample, tmp_path, monkeypatch):
    with pytest.raises(DatasetError, match=r"(?s)not found; download Aachen Day-Night.*"
                                           r"database_and_query_images\.zip.*--data-dir"):
        aachen.prepare("aachen", tmp_path / "missing", tmp_path / "w")
    with pytest.raises(DatasetError, match=r"aachen_v_1_1/images\.bin"):
        aachen.prepare("aachen_v1.1", sample, tmp_path / "w")
    monkeypatch.setattr(aachen, "MAX_EXHAUSTIVE_DB", 2)
    with pytest.raises(DatasetError, match="3 database images is too many.*--pairs-loc"):
        aachen.prepare("aachen", sample, tmp_path / "w")
    partial = tmp_path / "netvlad.txt"
    partial.write_text(f"{QUERIES[0]} db/1045.jpg\n")
    with pytest.raises(DatasetError, match="has no pairs for 3 of 4 queries"):
        aachen.prepare("aachen", sample, tmp_path / "w", pairs_loc=partial)
    partial.write_text("".join(f"{q} db/4446.jpg\n" for q in QUERIES))
    (split,) = aachen.prepare("aachen", sample, tmp_path / "w", pairs_loc=partial)
    assert split.pairs_loc == partial
    monkeypatch.setattr(aachen, "NUM_COVISIBLE", 1)
    (split,) = aachen.prepare("aachen", sample, tmp_path / "w2", pairs_loc=partial)
    assert read_pairs(split.pairs_db) == [("db/1045.jpg", "db/4446.jpg"), ("db/4446.jpg", "db/1045.jpg")]


# --------------------------------------------------------------------------------- synthetic Aachen-shaped tree
def frustum_points(rec: pycolmap.Reconstruction, per_image: int = 40, depth: float = 12.0, seed: int = 0):
    """Points in front of each camera and the cameras they project into (for NVM tracks; no occlusion test)."""
    rng = np.random.default_rng(seed)
    images = sorted(rec.images.values(), key=lambda im: im.image_id)
    xyz, obs = [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        uv = rng.uniform([0, 0], [cam.width, cam.height], (per_image, 2))
        rays = np.concatenate([cam.cam_from_img(uv), np.ones((per_image, 1))], 1)
        world = im.cam_from_world().inverse()
        for p in rays * depth * rng.uniform(0.7, 1.3, (per_image, 1)):
            X = world * p
            seen = []
            for j, other in enumerate(images):
                pc = other.cam_from_world() * X
                if pc[2] <= 0.5:
                    continue
                c = rec.cameras[other.camera_id]
                x = c.img_from_cam(pc)
                if 0 <= x[0] < c.width and 0 <= x[1] < c.height:
                    seen.append((j, x))
            if len(seen) >= 2:
                k = len(xyz)
                xyz.append(X)
                obs += [(k, j, x[0], x[1]) for j, x in seen]
    return np.array(xyz), np.array(obs)


def build_aachen_tree(base: Path, **scene):
    """An Aachen v1.0-shaped folder from the synthetic scene: same folder and file names, NVM from its reference."""
    from loc_pipeline.datasets import synthetic
    src = synthetic.generate(base / "synthetic", width=640, height=480, **scene)
    root = base / "aachen"
    shutil.copytree(src / "images_upright", root / "images_upright")
    shutil.copytree(src / "queries", root / "queries")
    (root / "3D-models").mkdir()
    shutil.copy(src / "3D-models" / "database_intrinsics.txt", root / "3D-models" / "database_intrinsics.txt")
    ref = pycolmap.Reconstruction(str(src / "3D-models" / "reference"))
    cameras = []
    for im in sorted(ref.images.values(), key=lambda im: im.image_id):
        pose = im.cam_from_world()
        cameras.append(nvm.NVMCamera(im.name, float(ref.cameras[im.camera_id].mean_focal_length()),
                                     nvm.rotmat_to_qvec(pose.rotation.matrix()), pose.inverse().translation, 0.0))
    xyz, obs = frustum_points(ref)
    model = nvm.NVMModel(cameras, xyz, np.full((len(xyz), 3), 128, np.uint8), obs[:, 0].astype(int),
                         obs[:, 1].astype(int), np.arange(len(obs)), obs[:, 2:4])
    nvm.write_nvm(root / "3D-models" / "aachen_cvpr2018_db.nvm", model)
    return root, src, ref, model


@pytest.fixture(scope="module")
def synthetic_aachen(tmp_path_factory):
    return build_aachen_tree(tmp_path_factory.mktemp("synthetic_aachen"), num_db=6, num_day=2, num_night=2)


def test_prepare_reads_synthetic_aachen_tree(synthetic_aachen, tmp_path, monkeypatch):
    root, src, ref, model = synthetic_aachen
    monkeypatch.setattr(aachen, "NUM_COVISIBLE", 2)
    gt_file = src / "gt" / "query_poses.txt"
    (split,) = aachen.prepare("aachen", root, tmp_path, gt=gt_file)
    assert split.db_names == [f"db/db_{i:04d}.jpg" for i in range(6)]
    assert split.conditions == {"query/day/day_0000.jpg": "day", "query/day/day_0001.jpg": "day",
                                "query/night/night_0000.jpg": "night", "query/night/night_0001.jpg": "night"}
    assert set(split.gt) == set(split.conditions) and "no_gt_message" not in split.extra
    rec = pycolmap.Reconstruction(str(split.reference_model))
    by_name = {im.name: im for im in rec.images.values()}
    for im in ref.images.values():
        a, b = by_name[im.name].cam_from_world(), im.cam_from_world()
        assert np.allclose(a.rotation.matrix(), b.rotation.matrix(), atol=1e-9)
        assert np.allclose(a.translation, b.translation, atol=1e-9)
        ca, cb = rec.cameras[by_name[im.name].camera_id], ref.cameras[im.camera_id]
        assert ca.model.name == "PINHOLE" and np.allclose(ca.params, cb.params, atol=1e-6)
    assert rec.num_points3D() == len(model.xyz)
    pairs = read_pairs(split.pairs_db)
    counts = model.covisibility()
    for a, b in pairs:
        i, j = model.names.index(a), model.names.index(b)
        assert counts[i, j] > 0 and (counts[i] > counts[i, j]).sum() < 2
    assert len(pairs) == sum(min(2, int((row > 0).sum())) for row in counts)


def localize_and_submit(root: Path, src: Path, tmp_path: Path, *options: str):
    """The CLI on the Aachen-shaped tree ``root`` with the GT of its source scene, then a submission from its
    results: the run's summary, the submission's info and its query names."""
    from loc_pipeline import localize
    gt = src / "gt" / "query_poses.txt"
    out = tmp_path / "out"
    assert localize.main(["--dataset", "aachen", "--data-dir", str(root), "--gt", str(gt), "--outputs", str(out),
                          "--no-report", *options]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    summary = manifest["evaluation"]["summary"]["aachen"]
    (split,) = aachen.prepare("aachen", root, out / "derived", gt=gt)
    info = submission.write_submission(tmp_path / "submission.txt", split, out / "results.txt")
    names = [line.split()[0] for line in (tmp_path / "submission.txt").read_text().splitlines()]
    return summary, info, names


def test_cli_end_to_end_on_the_small_synthetic_aachen_tree(synthetic_aachen, tmp_path):
    """The fast counterpart of the test below: the 6 db images and 2 + 2 queries of ``synthetic_aachen``, 1024
    keypoints."""
    root, src, _, _ = synthetic_aachen
    summary, info, names = localize_and_submit(root, src, tmp_path, "--set", "extract.max_keypoints=1024")
    # both day queries measured (the night ones fail on 6 db images at 1024 keypoints); one of slack for another CPU
    assert summary["all"]["num_queries"] == 4 and summary["all"]["num_localized"] >= 1, summary
    assert info["num_queries"] == 4 and info["num_localized"] == summary["all"]["num_localized"]
    assert names == [f"day_{i:04d}.jpg" for i in range(2)] + [f"night_{i:04d}.jpg" for i in range(2)]


@pytest.mark.slow
def test_cli_end_to_end_on_synthetic_aachen_tree(tmp_path):
    """The whole CLI on an Aachen-shaped synthetic tree with GT; 36 db images (6 barely overlap)."""
    root, src, _, _ = build_aachen_tree(tmp_path, num_db=36, num_day=3, num_night=3)
    summary, info, names = localize_and_submit(root, src, tmp_path)
    assert summary["all"]["num_queries"] == 6 and summary["all"]["num_localized"] >= 3, summary
    assert info["num_queries"] == 6 and info["num_localized"] == summary["all"]["num_localized"]
    assert names == [f"day_{i:04d}.jpg" for i in range(3)] + [f"night_{i:04d}.jpg" for i in range(3)]
