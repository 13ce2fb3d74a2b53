"""The Ray executor writes the same files as a local run, survives a killed worker, resumes, stays on loopback."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from loc_pipeline import config as config_mod, extract, localize, match
from loc_pipeline.runtime import executor
from loc_pipeline.formats.io import h5_differences, write_pairs

from conftest import TOWN_ARGS

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="Ray is not installed: pip install -e '.[ray]' (the Makefile's test target does)")

ROOT = Path(__file__).resolve().parents[1]
RAY = dict(executor.DEFAULT_CONF, name="ray", local_cpus=2, threads=1, chunk_images=4, chunk_pairs=8)


@pytest.fixture(scope="module")
def scene(small_town):
    return small_town


@pytest.fixture(scope="module")
def cluster():
    """One local Ray cluster for the module; torch on one thread here too, as in the tasks (same rounding).

    Yields the listening sockets from before the cluster started."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    before = listening_sockets()
    with executor.session(RAY):
        yield before
    torch.set_num_threads(threads)


def listening_sockets() -> set[tuple[str, str]]:
    """(address, port) of every TCP socket in LISTEN state, from /proc/net/tcp and tcp6 (hex, as the kernel writes)."""
    out = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if path.exists():
            for line in path.read_text().splitlines()[1:]:
                fields = line.split()
                if fields[3] == "0A":
                    out.add(tuple(fields[1].split(":")))
    return out


def is_loopback(hex_address: str) -> bool:
    """127.0.0.0/8, ::1 or ::ffff:127.x.y.z in /proc/net's notation (32-bit words, little-endian)."""
    if len(hex_address) == 8:
        return hex_address.endswith("7F")
    return hex_address == "00000000000000000000000001000000" or (
        hex_address.startswith("0000000000000000FFFF0000") and hex_address.endswith("7F"))


def test_local_cluster_listens_on_loopback_only(cluster):
    import ray
    assert ray.is_initialized()
    opened = listening_sockets() - cluster
    assert opened, "the Ray cluster should have opened ports"
    public = sorted(a for a in opened if not is_loopback(a[0]))
    assert not public, f"Ray listens beyond loopback: {public}"


def test_localize_with_ray_gives_identical_results_and_files(scene, town_run, cluster, tmp_path):
    """The local run is the session's (conftest.town_run: the same options, torch on one thread as the tasks)."""
    args = [*TOWN_ARGS, "--data-dir", str(scene), "--no-report"]
    assert localize.main([*args, "--outputs", str(tmp_path / "ray"), "--executor", "ray"]) == 0
    local = json.loads((town_run / "manifest.json").read_text())
    remote = json.loads((tmp_path / "ray" / "manifest.json").read_text())
    assert local["config"]["executor"]["name"] == "local" and remote["config"]["executor"]["name"] == "ray"
    assert (tmp_path / "ray" / "results.txt").read_text() == (town_run / "results.txt").read_text()
    for key in ("features", "matches_db", "matches_loc"):
        assert not list((tmp_path / "ray").glob("*.parts")), "parts left behind"
        assert h5_differences(Path(local[key]), Path(remote[key])) == [], key


@pytest.fixture(scope="module")
def features(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("feats") / "features.h5"
    names = extract.list_images(scene / "images_upright")[:8]
    extract.main({"max_keypoints": 512}, scene / "images_upright", out, names)
    return out, names


def test_lecot_matches_equal_local(features, cluster, tmp_path):
    path, names = features
    pairs = write_pairs(tmp_path / "pairs.txt", [(a, b) for i, a in enumerate(names) for b in names[i + 1:i + 3]])
    conf = {"name": "lecot"}
    match.main(conf, pairs, path, tmp_path / "local.h5")
    match.main(conf, pairs, path, tmp_path / "ray.h5", executor=dict(RAY, chunk_pairs=3))
    assert h5_differences(tmp_path / "local.h5", tmp_path / "ray.h5") == []


def test_extract_error_in_a_task_names_the_image(scene, cluster, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for name in extract.list_images(scene / "images_upright")[:3]:
        (images / Path(name).name).write_bytes((scene / "images_upright" / name).read_bytes())
    (images / "broken.jpg").write_bytes(b"")
    with pytest.raises(extract.ImageError, match="broken.jpg"):
        extract.main({"max_keypoints": 256}, images, tmp_path / "f.h5", executor=RAY)
    extract.main({"max_keypoints": 256}, images, tmp_path / "f.h5", skip_unreadable=True, executor=RAY)
    assert (tmp_path / "f_skipped.txt").read_text().split() == ["broken.jpg"]


MATCH_SCRIPT = textwrap.dedent("""
    import logging, sys, torch
    from pathlib import Path
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from loc_pipeline import match
    from loc_pipeline.runtime import executor
    torch.set_num_threads(1)
    conf = dict(executor.DEFAULT_CONF, name="ray", local_cpus=2, threads=1, chunk_pairs=4, max_retries=int(sys.argv[4]))
    match.main({"name": "nearest_neighbor"}, Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), executor=conf)
""")


def run_match_script(tmp_path, pairs, features_path, out, retries, **env):
    script = tmp_path / "match_ray.py"
    script.write_text(MATCH_SCRIPT)
    environ = {**os.environ, "LOC_PIPELINE_FLUSH_ITEMS": "1", **env}
    return subprocess.run([sys.executable, str(script), str(pairs), str(features_path), str(out), str(retries)],
                          cwd=ROOT, env=environ, capture_output=True, text=True, timeout=600)


def all_pairs(names):
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def local_match(pairs, features_path, out):
    """The reference: a local run on one torch thread, as the tasks run."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        match.main({"name": "nearest_neighbor"}, pairs, features_path, out)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def failed_then_resumed(features, tmp_path_factory) -> SimpleNamespace:
    """A Ray match run that a killed worker fails (no retries), then its rerun with 3 retries in which a worker is
    killed once more, and the local reference: what each left behind, for the two tests below (every run starts a
    Ray cluster, about 10 s whatever the pairs: two runs instead of three)."""
    path, names = features
    tmp_path = tmp_path_factory.mktemp("ray_kills")
    pairs = write_pairs(tmp_path / "pairs.txt", all_pairs(names))
    failed = run_match_script(tmp_path, pairs, path, tmp_path / "ray.h5", 0, LOC_PIPELINE_KILL_AT="match:3")
    parts = list((tmp_path / "ray.h5.parts").glob("part-ray-*.h5"))
    merged_after_failure = (tmp_path / "ray.h5").exists()
    marker = tmp_path / "killed"
    again = run_match_script(tmp_path, pairs, path, tmp_path / "ray.h5", 3,
                             LOC_PIPELINE_KILL_AT="match:2", LOC_PIPELINE_KILL_MARKER=str(marker))
    local_match(pairs, path, tmp_path / "local.h5")
    return SimpleNamespace(failed=failed, parts=parts, merged_after_failure=merged_after_failure, again=again,
                           killed=marker.exists(), ray=tmp_path / "ray.h5", local=tmp_path / "local.h5")


def test_killed_worker_is_retried_and_the_file_is_unchanged(failed_then_resumed):
    run = failed_then_resumed
    assert run.again.returncode == 0, run.again.stderr[-3000:]
    assert run.killed, "no worker was killed"
    assert h5_differences(run.local, run.ray) == []


def test_failed_tasks_keep_their_parts_and_a_rerun_resumes(failed_then_resumed):
    run = failed_then_resumed
    assert run.failed.returncode != 0
    assert "rerun to resume" in run.failed.stderr, run.failed.stderr[-3000:]
    assert run.parts and not run.merged_after_failure
    assert run.again.returncode == 0, run.again.stderr[-3000:]
    resumed = [line for line in run.again.stderr.splitlines() if "already done" in line]
    assert resumed and " 0 already done" not in resumed[-1], resumed
    assert h5_differences(run.local, run.ray) == []


def test_config_and_missing_ray_are_refused_by_name(monkeypatch):
    with pytest.raises(config_mod.ConfigError, match="executor.name"):
        config_mod.load(overrides=["executor.name=spark"])
    with pytest.raises(config_mod.ConfigError, match="executor.chunk_pairs"):
        config_mod.load(overrides=["executor.chunk_pairs=0"])
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(executor.ExecutorError, match=r"pip install -e \"\.\[ray\]\""):
        with executor.session(RAY):
            pass
    assert localize.main(["--ray-address", "auto"]) == 2
