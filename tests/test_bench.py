"""The benchmark runs end to end on tiny sizes, and the batched match stage stores what one pair at a time does."""
import importlib.util
import json
import sys

import h5py
import numpy as np
import pytest
import torch

from loc_pipeline import match
from loc_pipeline.bench import kernels as bench
from loc_pipeline.formats.io import write_pairs
from matchers.presets import PRESETS
from untrained import PAPER, untrained
from numerics import SCORE_TOL, assert_decisions_agree


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_quick_writes_json_and_markdown_only_to_out(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert bench.main(["--quick", "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    result = json.loads((tmp_path / "out" / "bench.json").read_text())
    assert {r["matcher"] for r in result["matchers"]} == set(bench.MATCHERS)
    assert all(r["n"] == 64 and r["single"]["ms_per_pair"] > 0 and r["single"]["gflop_per_pair"] > 0
               for r in result["matchers"] if r["matcher"] != "NN-mutual")
    assert {r["method"] for r in result["ransac"]} <= {"opencv", "pycolmap"} and result["ransac"]
    for r in result["match_stage"]["rows"]:
        # batched and one-by-one take different kernels: decisions may flip only rarely and next to the threshold
        assert r["matches0_differing"] <= max(2, 0.02 * r["matches0_entries"]), r
        network = PRESETS[r["matcher"]]["name"]
        if network in SCORE_TOL:
            assert r["flip_max_distance_from_0.5"] <= SCORE_TOL[network], r
    assert result["gemm"]["best_flops"] > 0 and result["machine"]["threads"] == 1
    text = (tmp_path / "out" / "bench.md").read_text()
    assert "| lecot-paper | 64 |" in text and "--quick" in text and "GFLOP/s" in text


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")
def test_cuda_without_gpu_is_a_clear_error(tmp_path, capsys):
    assert bench.main(["--device", "cuda", "--quick", "--out", str(tmp_path)]) == 2
    assert "no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "bench.json").exists()


def features(path, sizes):
    """Synthetic two-view features: images of equal and of different keypoint counts and image sizes."""
    with h5py.File(path, "w") as f:
        for i, (n, size) in enumerate(sizes):
            pair = bench.two_view_pair(n, seed=i // 2)
            g = f.create_group(f"img{i}.jpg")
            g["keypoints"] = pair[f"keypoints{i % 2}"] * np.float32(size[0] / bench.IMAGE_SIZE[0])
            g["descriptors"] = pair[f"descriptors{i % 2}"]
            g["scores"] = np.ones(n, np.float32)
            g["image_size"] = np.array(size, np.int64)
    return [f"img{i}.jpg" for i in range(len(sizes))]


@pytest.mark.numerics
@pytest.mark.parametrize("name", ["nearest_neighbor", "lecot", "oanet", "cne"])
def test_batched_match_stage_equals_one_pair_at_a_time(tmp_path, name):
    sizes = [(96, (640, 480))] * 4 + [(80, (640, 480)), (96, (800, 600))]
    names = features(tmp_path / "f.h5", sizes)
    pairs_path = write_pairs(tmp_path / "pairs.txt", [(a, b) for i, a in enumerate(names) for b in names[i + 1:]])
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    intrinsics = {n: K for n in names[:3]}
    conf = {"name": name} if name == "nearest_neighbor" else {"name": name, **untrained(name, PAPER)}
    stored = {}
    for batch_size in (1, 4):
        torch.manual_seed(0)
        out = tmp_path / f"m{batch_size}.h5"
        match.main(conf, pairs_path, tmp_path / "f.h5", out, intrinsics=intrinsics, batch_size=batch_size)
        stored[batch_size] = bench.read_matches(out)
        with h5py.File(out) as f:
            stored[batch_size, "scores"] = {k: f[k.replace("matches0", "matching_scores0")][()]
                                            for k in stored[batch_size]}
    assert len(stored[1]) == 15 and stored[1].keys() == stored[4].keys()
    for key in stored[1]:
        a, b = (stored[4][key], stored[4, "scores"][key]), (stored[1][key], stored[1, "scores"][key])
        if name == "nearest_neighbor":
            same = a[0] == b[0]
            assert (~same).sum() <= 2, f"{key}: {(~same).sum()} NN matches differ between batch sizes"
            np.testing.assert_allclose(a[1][same], b[1][same], atol=1e-5, rtol=0, err_msg=key)
        else:
            assert_decisions_agree(*a, *b, score_atol=SCORE_TOL[name], margin=SCORE_TOL[name], label=key)
    if name == "nearest_neighbor":
        assert sum((m > -1).sum() for m in stored[1].values()) > 100


def test_batches_group_equal_shapes_and_calibration(tmp_path):
    sizes = [(96, (640, 480))] * 4 + [(80, (640, 480)), (96, (800, 600))]
    names = features(tmp_path / "f.h5", sizes)
    cache = match.FeatureCache(tmp_path / "f.h5")
    try:
        pairs = [(names[0], names[1]), (names[0], names[2]), (names[1], names[2]), (names[0], names[4]),
                 (names[0], names[5]), (names[2], names[3])]
        batches = match.batch_pairs(pairs, cache, {n: np.eye(3) for n in names[:3]}, batch_size=2)
    finally:
        cache.close()
    assert sorted(map(len, batches)) == [1, 1, 1, 1, 2]
    assert [(names[0], names[1]), (names[0], names[2])] in batches


def test_scale_bench_refuses_an_unknown_rate_matcher_before_running(tmp_path, capsys):
    from loc_pipeline.bench import scale as bench_scale
    assert bench_scale.main(["--rate-matchers", "NN-ratio", "lecot-fast", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--rate-matchers" in err and "lecot-fast" in err and "lecot-ratio" in err
    assert not (tmp_path / "scale.json").exists()
    assert bench_scale.main(["--rate-matchers", "lecot:max_candidate=1024", "--out", str(tmp_path)]) == 2
    assert "max_candidate" in capsys.readouterr().err
    assert bench_scale.rate_matcher("lecot:max_candidates=1024,cascade_inliers=100") == {
        "name": "lecot", "max_candidates": 1024, "cascade_inliers": 100}


def test_scale_plan_has_a_match_row_for_every_rated_preset():
    from loc_pipeline.bench import scale as bench_scale
    stages = dict.fromkeys(bench_scale.STAGES, 1.0)
    rows = [{"size": 12, "mode": "ray-1", "stage_total_s": 7.0, "stages_s": stages}]
    rates = {"extract_img_per_s": 2.0, "NN-ratio_pairs_per_s": 4.0, "lecot_pairs_per_s": 0.1,
             "lecot-ratio_pairs_per_s": 0.5, "images": 10}
    hours = bench_scale.plan(rows, rates)["hours_1_worker"]
    pairs = bench_scale.AACHEN_V11["db_pairs"] + bench_scale.AACHEN_V11["loc_pairs"]
    assert hours["match (lecot)"] == pytest.approx(pairs / 0.1 / 3600)
    assert hours["match (lecot)"] / hours["match (lecot-ratio)"] == pytest.approx(5.0)
    assert {"match (NN-ratio)", "match (lecot)", "match (lecot-ratio)"} <= set(hours)


def test_scale_rows_plan_and_markdown_from_runs_on_disk(town_run, tmp_path):
    """The scale bench's rows, plan and markdown from runs already made (the fast counterpart of the test below,
    which makes them in subprocesses): the session's town run as the local run, a copy of it as the ray-1 run,
    and a copy with other results as a ray-2 run."""
    from loc_pipeline.bench import scale as bench_scale
    from loc_pipeline.bench.machine import machine
    from conftest import copy_run
    same, other = copy_run(town_run, tmp_path / "ray-1"), copy_run(town_run, tmp_path / "ray-2")
    (other / "results.txt").write_text((other / "results.txt").read_text().replace("0", "1", 1))
    run = {"wall_s": 9.0, "manifest": json.loads((town_run / "manifest.json").read_text()), "command": "localize"}
    local = bench_scale.summarize(12, "local", run, town_run, None)
    rows = [local, bench_scale.summarize(12, "ray-1", run, same, town_run),
            bench_scale.summarize(12, "ray-2", run, other, town_run)]
    assert rows[1]["identical_to_local"], rows[1]["differences"]
    assert not rows[2]["identical_to_local"]
    assert all(local["stages_s"][s] is not None for s in bench_scale.STAGES)
    assert local["peak_rss_mib"]["extract"] > 0
    assert local["db_pairs"] == 12 * 11 / 2 and local["loc_pairs"] == 6 * 12, "exhaustive pairs of the town"
    assert local["stage_total_s"] == round(sum(local["stages_s"].values()), 1)
    rates = {"extract_img_per_s": 2.0, "nearest_neighbor_pairs_per_s": 40.0, "images": 10, "keypoints": 256,
             "source": "embedded-town images"}
    result = {"date": "today", "command": "python -m loc_pipeline.bench --scale", "machine": machine(torch.device("cpu")),
              "keypoints": 1024, "matcher": "NN-ratio", "rows": rows, "rates": rates, "load_average_end": [1.0] * 3,
              "seconds": 60.0, "plan": bench_scale.plan(rows, rates)}
    hours = result["plan"]["hours_1_worker"]
    assert hours["extract"] > 0 and hours["match (nearest_neighbor)"] > 0
    assert result["plan"]["efficiency_2_workers"] == pytest.approx(0.5)
    text = bench_scale.markdown(result)
    assert "Aachen v1.1" in text and "| 12 | 4 | 66 | 72 | ray-1 |" in text and "| **no** |" in text


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed: pip install -e '.[ray]'")
def test_scale_bench_compares_local_and_ray_and_plans_aachen(tmp_path):
    from loc_pipeline.bench import scale as bench_scale
    code = bench_scale.main(["--sizes", "12", "--modes", "local", "ray-1", "--keypoints", "256",
                             "--rate-keypoints", "256", "--rate-matchers", "nearest_neighbor",
                             "--out", str(tmp_path)])
    assert code == 0
    result = json.loads((tmp_path / "scale.json").read_text())
    local, ray = result["rows"]
    assert (local["mode"], ray["mode"]) == ("local", "ray-1")
    assert ray["identical_to_local"], ray["differences"]
    assert all(local["stages_s"][s] is not None for s in bench_scale.STAGES)
    assert local["peak_rss_mib"]["extract"] > 0
    assert local["loc_pairs"] == 4 * 10, "VLAD top 10 for each of the 4 queries"
    hours = result["plan"]["hours_1_worker"]
    assert hours["extract"] > 0 and hours["match (nearest_neighbor)"] > 0
    assert "Aachen v1.1" in (tmp_path / "scale.md").read_text()


def stand_in_checkout(root):
    """A folder laid out as an hloc checkout whose ``NearestNeighbor`` is the project's own matcher (not hloc's
    code: the peer benchmark only needs the layout and the class)."""
    matchers_dir = root / "hloc" / "matchers"
    matchers_dir.mkdir(parents=True)
    (root / "hloc" / "__init__.py").write_text("")
    (matchers_dir / "__init__.py").write_text("")
    (matchers_dir / "nearest_neighbor.py").write_text("from matchers.nearest_neighbor import NearestNeighbor\n")
    return root


def test_peer_bench_times_every_kernel_and_checks_the_matches(tmp_path, monkeypatch):
    from loc_pipeline.bench import peer
    for name in [m for m in sys.modules if m.split(".")[0] == peer.PEER_PACKAGE]:
        monkeypatch.delitem(sys.modules, name)
    names = features(tmp_path / "features.h5", [(300, (640, 480)), (257, (640, 480)), (300, (800, 600))])
    out = tmp_path / "out"
    argv = ["--peer", "hloc", str(stand_in_checkout(tmp_path / "checkout")), "--features",
            str(tmp_path / "features.h5"), "--repeats", "1", "--out", str(out)]
    assert peer.main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["peer.json", "peer.md"]
    result = json.loads((out / "peer.json").read_text())["result"]
    assert result["pairs"] == len(names) * (len(names) - 1) // 2 == 3
    assert result["identical_pairs"] == {"matcher": 3, "kernel": 3}
    assert set(result["ms_median"]) == {"gemm", "hloc", "matcher", "kernel"}
    assert "| kernel |" in (out / "peer.md").read_text()
    for name in [m for m in sys.modules if m.split(".")[0] == peer.PEER_PACKAGE]:
        monkeypatch.delitem(sys.modules, name)


def test_peer_bench_names_a_folder_without_hloc(tmp_path, capsys):
    from loc_pipeline.bench import peer
    assert peer.main(["--peer", "hloc", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "hloc/matchers/nearest_neighbor.py not found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_one_pair_at_a_time_reads_in_a_thread_and_each_image_once(tmp_path, monkeypatch):
    import threading
    names = features(tmp_path / "features.h5", [(64, (640, 480))] * 4)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    reads = []
    real = match.FeatureCache.__call__

    def counting(self, name):
        if name not in self.cache:
            reads.append((name, threading.current_thread().name))
        return real(self, name)

    monkeypatch.setattr(match.FeatureCache, "__call__", counting)
    out = match.main({"name": "nearest_neighbor"}, write_pairs(tmp_path / "pairs.txt", pairs),
                     tmp_path / "features.h5", tmp_path / "matches.h5")
    assert sorted(n for n, _ in reads) == sorted(names), "pairs sharing an image reuse its features"
    assert all(t.startswith("match-read") for _, t in reads), reads
    assert len(bench.read_matches(out)) == len(pairs)
    settings = match.thread_settings()
    assert settings["torch_intra_op"] == torch.get_num_threads() == 1 and settings["read"] == settings["write"] == 1


def test_end_to_end_bench_names_a_folder_without_hloc(tmp_path, capsys):
    from loc_pipeline.bench import e2e
    assert e2e.main(["--peer", "hloc", str(tmp_path), "--e2e", "--out", str(tmp_path / "out")]) == 2
    assert "hloc/matchers/nearest_neighbor.py not found" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_hloc_s_two_view_geometries_with_inliers_become_calibrated():
    import pycolmap
    from loc_pipeline.bench.e2e import CalibratedGeometries
    shim = CalibratedGeometries()
    made = shim.TwoViewGeometry(inlier_matches=np.array([[0, 1], [2, 3]], np.uint32))
    assert made.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED and len(made.inlier_matches) == 2
    assert shim.TwoViewGeometry().config == pycolmap.TwoViewGeometry().config
    assert shim.Rigid3d is pycolmap.Rigid3d


def test_pruner_cost_times_every_step_and_restores_the_pruner():
    import matchers.pruner as pruner_mod
    from loc_pipeline.bench import pruner_cost
    originals = (pruner_mod.nearest_neighbors, pruner_mod.normalized_coordinates)
    pair = bench.two_view_pair(200, 0)
    data = [bench.matcher_inputs([pair], torch.device("cpu"))]
    row = pruner_cost.measure_one("cne-paper", data, 1, 1e11)
    assert row["candidates_mean"] == 200 and row["gflop_per_pair"] > 0 and row["kind"] == "nn"
    assert set(row["steps_ms"]) == set(pruner_cost.STEPS) and row["steps_ms"]["network"] > 0
    assert sum(row["steps_ms"].values()) == pytest.approx(row["ms_per_pair"])
    assert (pruner_mod.nearest_neighbors, pruner_mod.normalized_coordinates) == originals


def test_pairs_are_checked_against_the_features_by_name(tmp_path):
    from loc_pipeline.formats.io import list_h5_names
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        for name in ("db/a.jpg", "b.jpg"):
            f.create_dataset(f"{name}/keypoints", data=np.zeros((3, 2), np.float32))
        f.create_group("empty.jpg")
    candidates = ["db/a.jpg", "b.jpg", "db", "empty.jpg", "flat.jpg", "c.jpg", "db/a.jpg/keypoints", "x/y.jpg"]
    with h5py.File(path, "r") as f:
        assert sorted(n for n in candidates if match.has_features(f, n)) == list_h5_names(path) == ["b.jpg", "db/a.jpg"]
    match.check_names([("db/a.jpg", "b.jpg")], path, tmp_path / "pairs.txt")
    with pytest.raises(match.PairsError, match=r"pairs.txt: 2 image\(s\) have no features in .*: c.jpg, db$"):
        match.check_names([("db/a.jpg", "c.jpg"), ("db", "b.jpg")], path, tmp_path / "pairs.txt")


def test_gpu_check_pieces_on_the_cpu():
    """The GPU report's equivalence and forward rows, on the CPU: float32 against float64 agrees to float32's noise,
    and a batched call costs less a pair than a single one."""
    from loc_pipeline.bench import gpu_check
    row = gpu_check.equivalence("oanet-paper", torch.device("cpu"), 128)
    assert row["logits_max_abs"] < 1e-2 and row["essential_max_abs"] < 1e-3 and row["decisions_agree"] > 0.95
    cost = gpu_check.forward_cost("cne", torch.device("cpu"), 128, 4, 2)
    assert cost["single"]["ms_per_pair"] > 0 and cost["batched"]["batch"] == 4


@pytest.mark.slow
def test_gpu_check_runs_end_to_end_on_the_cpu(tmp_path, capsys):
    """``--gpu-check --device cpu --small``: every section of the report, the training loss falling, the town
    localized."""
    from loc_pipeline.bench import gpu_check
    assert gpu_check.main(["--device", "cpu", "--small", "--repeats", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "gpu_check.json").read_text())
    assert [r["preset"] for r in result["equivalence"]] == list(gpu_check.NETWORKS)
    assert len(result["forward"]) == 2 * len(gpu_check.NETWORKS)
    assert result["training"]["iterations"] == 4 and result["localization"]["exit"] == 0
    text = (tmp_path / "gpu_check.md").read_text()
    assert "### Equivalence" in text and "### Localization" in text and "synthetic:" in text
    if not torch.cuda.is_available():
        assert gpu_check.main(["--device", "cuda", "--out", str(tmp_path / "x")]) == 2
        assert "no CUDA GPU" in capsys.readouterr().err
