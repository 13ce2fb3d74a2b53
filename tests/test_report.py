"""The run's HTML report: written by localize, self-contained, and checked in a real headless Chromium (what
rendered: no console errors, the 3D plot's canvas, a non-blank plot, the accuracy numbers of table.md)."""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from loc_pipeline import localize, report

from browser import DevTools, chromium_path, open_page
from conftest import TOWN_ARGS, copy_run

READY = "document.body.dataset.scenesReady >= 1"


def plotly_missing() -> bool:
    from loc_pipeline.viz import plotly_available
    return not plotly_available()


@pytest.fixture(scope="module")
def run_dir(town_run):
    """The session's NN-ratio run of the town, report included (conftest.town_run); a test that rewrites its files
    works on a copy."""
    return town_run


REQUIRE_BROWSER = "LOC_PIPELINE_REQUIRE_BROWSER"
"""Set (CI sets it, .ci/run): a missing chromium fails the browser checks instead of skipping them."""


@pytest.fixture(scope="module")
def browser():
    binary = chromium_path()
    if binary is None:
        message = "test_report browser checks: chromium not installed (apt-get install chromium)"
        if os.environ.get(REQUIRE_BROWSER):
            pytest.fail(f"{message}; {REQUIRE_BROWSER} is set")
        pytest.skip(message)
    tools = DevTools(binary)
    yield tools
    tools.close()


def check_in_browser(tools: DevTools, page_path: Path, table_md: Path | None) -> np.ndarray:
    """The browser assertions on one report; returns the plot's screenshot (H, W, 3)."""
    import cv2
    page = open_page(tools, page_path, READY, timeout=120)
    assert page.errors == [], page.errors
    assert page.requests and all(url.split(":")[0] in ("file", "data", "about") for url in page.requests), \
        page.requests
    assert page.evaluate("document.querySelectorAll('.scene3d canvas').length") >= 1
    assert page.evaluate("document.querySelector('.scene3d .gl-container, .scene3d canvas') !== null")
    shot = cv2.imdecode(np.frombuffer(page.screenshot(".scene3d"), np.uint8), cv2.IMREAD_COLOR)
    assert shot is not None and shot.shape[0] > 300 and shot.shape[1] > 300, None if shot is None else shot.shape
    body = shot[60:-20, 20:-20].reshape(-1, 3)
    not_white = (body.min(axis=1) < 200).mean()
    colours = len(np.unique(body // 16, axis=0))
    assert not_white > 0.002 and colours > 20, (not_white, colours)
    if table_md is not None:
        rendered = page.evaluate("Array.from(document.querySelectorAll('table.accuracy tr')).map("
                                 "r => Array.from(r.children).map(c => c.textContent.trim()))")
        assert rendered == report.table_cells(table_md.read_text())
    page.collect_errors()
    assert page.errors == [], page.errors
    return shot


def test_localize_writes_a_self_contained_report(run_dir):
    text = (run_dir / "report.html").read_text()
    outside_scripts = re.sub(r"<script>.*?</script>", "", text, flags=re.S)
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", outside_scripts), "the page links to the network"
    assert "plot_worst_queries" in text and "data:image/png;base64," in text
    table = (run_dir / "table.md").read_text()
    assert all(cell in text for row in report.table_cells(table) for cell in row if cell)
    if not plotly_missing():
        assert "Plotly.newPlot" in text and "scene-0" in text


def test_report_opens_in_chromium_with_the_plot_and_the_table(run_dir, browser):
    if plotly_missing():
        pytest.skip("test_report: plotly not installed (pip install -e '.[report]')")
    check_in_browser(browser, run_dir / "report.html", run_dir / "table.md")


def test_query_poses_carry_errors_inliers_and_ground_truth(run_dir, small_town):
    from loc_pipeline.formats.io import read_poses
    from loc_pipeline.viz import load_run, read_errors
    split = load_run(run_dir).splits[0]
    queries = report.query_poses(split, read_poses(small_town / "gt" / "query_poses.txt"))
    assert report.truth_agrees(queries)
    errors = read_errors(split.errors)
    assert {q.name for q in queries} == set(errors)
    for q in queries:
        assert q.truth is not None and q.camera is not None and q.inliers is not None
        assert q.error_t == errors[q.name][1]
        if q.estimate is not None and np.isfinite(q.error_t):
            from loc_pipeline.viz.scene3d import centre
            assert np.linalg.norm(centre(q.estimate) - centre(q.truth)) == pytest.approx(q.error_t, abs=1e-4)
    from loc_pipeline.viz import QueryPose
    other = [QueryPose(**{**q.__dict__, "truth": q.estimate}) for q in queries]
    assert not report.truth_agrees(other) or all(q.error_t == 0 or q.estimate is None for q in queries)


def test_report_cli_rewrites_the_page_and_refuses_a_folder_without_manifest(run_dir, tmp_path, capsys):
    run = copy_run(run_dir, tmp_path / "run")
    (run / "report.html").unlink()
    assert report.main([str(run), "--max-points", "500"]) == 0
    assert "500 of" in (run / "report.html").read_text() or "all " in (run / "report.html").read_text()
    assert report.main([str(tmp_path)]) == 2
    assert "manifest.json: no manifest" in capsys.readouterr().err


def test_no_report_skips_it(small_town, run_dir, tmp_path):
    out = copy_run(run_dir, tmp_path / "run", "report.html")
    assert localize.main([*TOWN_ARGS, "--data-dir", str(small_town), "--outputs", str(out), "--no-report"]) == 0
    assert not (out / "report.html").exists()


def test_page_without_plotly_has_a_note(run_dir, tmp_path, monkeypatch):
    from loc_pipeline.viz import scene3d
    monkeypatch.setattr(scene3d, "plotly_available", lambda: False)
    monkeypatch.setattr("loc_pipeline.viz.plotly_available", lambda: False)
    out = copy_run(run_dir, tmp_path / "run", "report.html")
    text = report.write_report(out).read_text()
    assert "needs plotly" in text and "Plotly.newPlot" not in text and "table" in text


def test_scene_subsamples_large_maps_and_says_so(run_dir):
    import pycolmap
    from loc_pipeline.viz import sample_points
    rec = pycolmap.Reconstruction(str(json.loads((run_dir / "manifest.json").read_text())["sfm"]))
    sample = sample_points(rec, max_points=100)
    assert len(sample.xyz) == 100 < sample.total and f"100 of {sample.total:,}" in sample.note
    again = sample_points(rec, max_points=100)
    assert np.array_equal(sample.xyz, again.xyz)
    assert sample_points(rec, max_points=10**9).note == f"all {rec.num_points3D():,} 3D points"


def test_reconstruction_folder_gets_a_map_page(run_dir, tmp_path, browser):
    if plotly_missing():
        pytest.skip("test_report: plotly not installed (pip install -e '.[report]')")
    manifest = json.loads((run_dir / "manifest.json").read_text())
    out = tmp_path / "map"
    shutil.copytree(manifest["sfm"], out / "sfm")
    (out / "manifest.json").write_text(json.dumps({"sfm": str(out / "sfm"), "stats": {"registered": 12}}))
    path = report.write_report(out)
    assert "Reconstruction" in path.read_text()
    check_in_browser(browser, path, None)


def test_lecot_run_report_opens_in_chromium(town_lecot_run, browser):
    """The same checks on a LeCoT run (conftest.town_lecot_run: the features reused from the NN run, the matches
    made by LeCoT)."""
    if plotly_missing():
        pytest.skip("test_report: plotly not installed (pip install -e '.[report]')")
    out = town_lecot_run
    assert "lecot" in (out / "report.html").read_text()
    check_in_browser(browser, out / "report.html", out / "table.md")


def test_queries_without_ground_truth_are_coloured_by_inliers(run_dir):
    if plotly_missing():
        pytest.skip("test_report: plotly not installed (pip install -e '.[report]')")
    from loc_pipeline.viz import load_run, plot_scene
    split = load_run(run_dir).splits[0]
    queries = report.query_poses(split, None)
    for q in queries:
        q.error_t = q.error_R = None
    fig = plot_scene(split.sfm, queries)
    markers = [t for t in fig.data if t.name and t.name.startswith("localized queries")]
    assert len(markers) == 1 and markers[0].marker.colorbar.title.text == "inliers"
    assert all("inliers" in text and "no ground truth" in text for text in markers[0].text)
    assert not any(t.name and t.name.startswith("ground truth") for t in fig.data)
