"""Integration: the real stages on the Strecha scenes of ../shared/data, asserting on pose accuracy.

The three scenes at the default settings take a minute or more (``slow``: make test-full); the checks of one fold's
outputs also run on one fountain-P11 fold localized as ``--dataset custom`` at 2048 keypoints (seconds)."""
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from loc_pipeline import extract, localization, localize, match, pairs, triangulate
from loc_pipeline.datasets import strecha
from loc_pipeline.formats.io import read_poses

from conftest import shared_path


FOLD = "fountain-P11/fold0"
"""The fold of ``strecha_run`` that the per-fold checks read."""


@pytest.fixture(scope="module")
def strecha_run(tmp_path_factory):
    data = shared_path("data", "strecha")
    out = tmp_path_factory.mktemp("strecha")
    code = localize.main(["--dataset", "strecha", "--data-dir", str(data), "--outputs", str(out), "--no-report"])
    assert code == 0
    return out, json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="module")
def fountain_custom(tmp_path_factory):
    """--dataset custom on a reference model and query list written from fountain-P11's fold 1, 2048 keypoints:
    the split, the output folder and its manifest."""
    from loc_pipeline.formats.io import write_poses, write_query_list
    tmp_path = tmp_path_factory.mktemp("fountain_custom")
    split = strecha.prepare(shared_path("data", "strecha", "fountain-P11"), tmp_path)[1]
    queries = write_query_list(tmp_path / "queries.txt", split.queries)
    gt = write_poses(tmp_path / "gt.txt", split.gt, basename=False)
    code = localize.main(["--dataset", "custom", "--images", str(split.image_dir), "--reference",
                          str(split.reference_model), "--queries", str(queries), "--gt", str(gt),
                          "--outputs", str(tmp_path / "out"), "--set", "extract.max_keypoints=2048", "--no-report"])
    assert code == 0
    return split, tmp_path / "out", json.loads((tmp_path / "out" / "manifest.json").read_text())


@pytest.fixture(params=["fountain-custom", pytest.param("strecha", marks=pytest.mark.slow)])
def fold(request, tmp_path_factory) -> dict:
    """The outputs of one localized fold (sfm, features, pairs_loc, matches_loc: paths) and its queries: the fold
    of ``fountain_custom`` and, in make test-full, fountain-P11/fold0 of ``strecha_run``."""
    keys = ("sfm", "features", "pairs_loc", "matches_loc")
    if request.param == "strecha":
        _, manifest = request.getfixturevalue("strecha_run")
        splits = {s.name: s for s in strecha.prepare(shared_path("data", "strecha", "fountain-P11"),
                                                     tmp_path_factory.mktemp("fold"))}
        return {**{key: Path(manifest[key][FOLD]) for key in keys}, "queries": splits[FOLD].queries}
    split, _, manifest = request.getfixturevalue("fountain_custom")
    return {**{key: Path(manifest[key]) for key in keys}, "queries": split.queries}


@pytest.mark.slow
def test_strecha_three_scenes_three_folds_accuracy(strecha_run):
    out, manifest = strecha_run
    pooled = manifest["evaluation"]["summary"]["pooled"]["day"]
    assert pooled["num_queries"] == 38
    assert pooled["recall"][0] >= 92.0, pooled  # 38/38 measured; two queries of slack for another CPU
    assert set(manifest) >= {"features", "pairs_db", "matches_db", "pairs_loc", "matches_loc", "sfm", "results",
                             "config", "versions", "timings_s"}
    assert (out / "table.md").read_text().count("fold") == 9


def test_triangulated_model_has_points_and_calibrated_geometries(fold):
    sfm = fold["sfm"]
    rec = pycolmap.Reconstruction(str(sfm))
    assert rec.num_points3D() > 500
    assert rec.compute_mean_reprojection_error() < 2.0
    with pycolmap.Database.open(str(sfm / "database.db")) as db:
        pair_ids, geometries = db.read_two_view_geometries()
        assert len(geometries) > 0
        assert all(g.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED for g in geometries)


def test_query_without_matches_is_recorded_failed(tmp_path, fold):
    features, sfm = fold["features"], fold["sfm"]
    rec = pycolmap.Reconstruction(str(sfm))
    db_name = next(iter(rec.images.values())).name
    query = "images/0000.jpg"
    camera = pycolmap.Camera(model="PINHOLE", width=1536, height=1024, params=[1380, 1380, 768, 512])
    pairs_path = pairs.exhaustive(tmp_path / "p.txt", [query], [db_name])
    matches = match.main({"name": "nearest_neighbor", "distance_threshold": 1e-6}, pairs_path, features,
                         tmp_path / "m.h5")
    results = localization.main(sfm, [(query, camera)], pairs_path, features, matches, tmp_path / "r.txt")
    assert read_poses(results) == {}
    assert localization.read_log(results)[query]["success"] == "0"


def test_covisibility_clustering_localizes_too(tmp_path, fold):
    queries = fold["queries"]
    results = localization.main(fold["sfm"], queries, fold["pairs_loc"], fold["features"], fold["matches_loc"],
                                tmp_path / "r.txt", {"covisibility_clustering": True})
    assert len(read_poses(results)) == len(queries)


def test_custom_dataset_from_a_colmap_model(fountain_custom):
    """--dataset custom on a reference model and query list written from the fountain fold (``fountain_custom``)."""
    _, _, manifest = fountain_custom
    day = manifest["evaluation"]["summary"]["custom"]["day"]
    # 100 % here on two CPUs; SIFT's SIMD code and RANSAC differ per CPU, so one query of slack
    assert day["recall"][0] >= 100.0 * (day["num_queries"] - 1) / day["num_queries"], day
