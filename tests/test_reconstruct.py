"""Structure from motion on real unposed photos (loc_pipeline.reconstruct), and training labels from its poses."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from conftest import shared_path
from loc_pipeline import config, reconstruct
from loc_pipeline import dump

ARGS = ["--set", "extract.max_keypoints=2048"]
# Structure from motion of whole Strecha scenes takes seconds to tens of seconds each: those tests are slow (make
# test-full); the parsers, the alignment, the refused camera and the reconstruction of five fountain-P11 images
# run in make test.


def strecha_centers(scene: Path) -> dict[str, np.ndarray]:
    return {Path(v.name).name: -v.R.T @ v.t for v in dump.load_strecha(scene).views}


def run_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "loc_pipeline.reconstruct", *args, *ARGS]
    return subprocess.run(cmd, env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module", params=[5, pytest.param(11, marks=pytest.mark.slow)], ids=lambda n: f"{n}-images")
def fountain(request, tmp_path_factory):
    """fountain-P11 reconstructed from its first 5 images (seconds) and, in make test-full, from all 11."""
    scene = shared_path("data", "strecha", "fountain-P11")
    out = tmp_path_factory.mktemp("fountain")
    images = scene / "images"
    if request.param < 11:
        images = tmp_path_factory.mktemp("fountain_images")
        for path in sorted(scene.joinpath("images").glob("*.jpg"))[:request.param]:
            (images / path.name).symlink_to(path)
    conf = config.load(overrides=["extract.max_keypoints=2048"])
    return scene, out, reconstruct.run(images, out, conf)


def test_reconstructs_every_strecha_image_within_centimetres(fountain):
    scene, out, manifest = fountain
    stats = manifest["stats"]
    assert stats["registered"] == stats["images"] == len(list(Path(manifest["images"]).glob("*.jpg")))
    assert stats["unregistered"] == []
    assert stats["models"] == 1
    assert stats["mean_reprojection_error_px"] < 1.0 and stats["mean_track_length"] > 2.5
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    errors = reconstruct.center_errors(rec, strecha_centers(scene))
    # fountain-P11's cameras are 1.4-9 m apart; after a similarity alignment the centres agree to a few cm
    assert max(errors.values()) < 0.05, errors
    assert (out / "manifest.json").exists()


def test_sfm_labels_agree_with_ground_truth_labels(fountain):
    """The same candidates (the reconstruction's own features) labelled with the SfM poses and with Strecha's
    surveyed poses."""
    from loc_pipeline.match import FeatureCache

    scene, out, manifest = fountain
    gt = {Path(v.name).name: v for v in dump.load_strecha(scene).views}
    sfm = {v.name: v for v in dump.load_colmap(scene / "images", out / "sfm").views}
    names = sorted(sfm)
    assert len(names) == manifest["stats"]["images"] and set(names) <= set(gt)
    agree, total, rot_err = 0, 0, []
    cache = FeatureCache(Path(manifest["features"]))
    for a, b in [(names[i], names[i + k]) for k in (1, 2) for i in range(len(names) - k)]:
        fa, fb = dump.as_arrays(cache(a)), dump.as_arrays(cache(b))
        labels = []
        for views in (gt, sfm):
            rec = dump.make_pair(views[a], views[b], fa, fb)
            labels.append(rec["ys"].ravel() < 1e-4)
            dR = rec["Rs"]
        rot_err.append(np.degrees(np.arccos(np.clip((np.trace(dump.relative_pose(gt[a], gt[b])[0].T @ dR) - 1) / 2,
                                                     -1, 1))))
        agree += int((labels[0] == labels[1]).sum())
        total += len(labels[0])
    cache.close()
    assert agree / total > 0.97, agree / total
    assert max(rot_err) < 0.5, rot_err


@pytest.mark.slow
def test_disconnected_collection_is_refused_by_name(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for scene, picks in (("fountain-P11", ("0000.jpg", "0001.jpg", "0002.jpg", "0003.jpg")),
                         ("Herz-Jesus-P8", ("0000.jpg", "0001.jpg", "0002.jpg", "0003.jpg"))):
        for name in picks:
            (photos / f"{scene[:4]}_{name}").symlink_to(shared_path("data", "strecha", scene, "images", name))
    proc = run_cli("--images", str(photos), "--outputs", str(tmp_path / "out"))
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "disconnected models" in proc.stderr or "registered" in proc.stderr, proc.stderr[-2000:]
    assert "foun_" in proc.stderr or "Herz_" in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "out" / "sfm").exists()
    assert list((tmp_path / "out").glob("features-*.h5")), "computed features must be kept"


@pytest.mark.slow
def test_killed_reconstruction_resumes(tmp_path):
    images = shared_path("data", "strecha", "Herz-Jesus-P8", "images")
    out = tmp_path / "out"
    killed = run_cli("--images", str(images), "--outputs", str(out), env={"LOC_PIPELINE_KILL_AT": "reconstruct:0"})
    assert killed.returncode == -signal.SIGKILL
    assert not (out / "sfm").exists() and (out / "sfm.partial").exists()
    resumed = run_cli("--images", str(images), "--outputs", str(out))
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "0 new, 8 already done" in resumed.stderr
    rec = pycolmap.Reconstruction(str(out / "sfm"))
    assert rec.num_reg_images() == 8 and not (out / "sfm.partial").exists()


def test_bad_camera_spec_is_named(tmp_path):
    proc = run_cli("--images", str(shared_path("data", "strecha", "Herz-Jesus-P8", "images")),
                   "--outputs", str(tmp_path / "o"), "--camera", "PINHOLE:1,2,3")
    assert proc.returncode == 2 and "PINHOLE takes 4 parameters, got 3" in proc.stderr, proc.stderr


def test_camera_files_parse_and_scale(tmp_path):
    cams = tmp_path / "cameras.txt"
    cams.write_text("# Camera list\n1 SIMPLE_RADIAL 3072 2304 2559.68 1536 1152 -0.0205\n")
    cam = reconstruct.parse_camera(str(cams)).scaled_to(1200, 900)
    np.testing.assert_allclose(cam.params, [2559.68 * 0.390625, 600, 450, -0.0205], rtol=1e-6)
    k = tmp_path / "K.txt"
    k.write_text("2905.88 0 1416\n0 2905.88 1064\n0 0 1\n")
    assert reconstruct.parse_camera(str(k)).params == [2905.88, 2905.88, 1416.0, 1064.0]
    with pytest.raises(ValueError, match="aspect ratio"):
        reconstruct.parse_camera(str(cams)).scaled_to(1200, 1200)


def test_similarity_alignment_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    R = dump.random_rotation(rng, 90)
    dst = 3.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = reconstruct.similarity_alignment(src, dst)
    assert s == pytest.approx(3.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])


@pytest.mark.slow
def test_custom_dataset_without_reference_builds_the_map_and_localizes(tmp_path):
    """--dataset custom --images --queries, no --reference: SfM of the other images, then localization."""
    from loc_pipeline import localize
    from loc_pipeline.formats.io import read_poses
    scene = shared_path("data", "strecha", "fountain-P11")
    views = {Path(v.name).name: v for v in dump.load_strecha(scene).views}
    held_out = ("0003.jpg", "0007.jpg", "0010.jpg")
    queries = tmp_path / "queries.txt"
    queries.write_text("".join(f"{n} PINHOLE 1536 1024 {views[n].K[0, 0]} {views[n].K[1, 1]} {views[n].K[0, 2]} "
                               f"{views[n].K[1, 2]}\n" for n in held_out))
    out = tmp_path / "out"
    assert localize.main(["--dataset", "custom", "--images", str(scene / "images"), "--queries", str(queries),
                          "--outputs", str(out), *ARGS]) == 0
    ref = pycolmap.Reconstruction(str(out / "derived" / "reference" / "sfm"))
    assert sorted(im.name for im in ref.images.values()) == sorted(set(views) - set(held_out))
    centers = strecha_centers(scene)
    mapped = {im.name: np.asarray(im.projection_center()) for im in ref.images.values()}
    s, R, t = reconstruct.similarity_alignment(np.array([mapped[n] for n in sorted(mapped)]),
                                               np.array([centers[n] for n in sorted(mapped)]))
    results = read_poses(out / "results.txt")
    assert sorted(results) == sorted(held_out)
    for name, pose in results.items():
        c = s * R @ np.asarray(pose.inverse().translation) + t
        assert np.linalg.norm(c - centers[name]) < 0.25, name
