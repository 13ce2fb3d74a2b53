"""``python -m experiments.results``: its registry and docs/results.md name the same sections and show the
same commands, and the tables it makes from real outputs are the ones the doc shows."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from experiments import results, results_tables
from tests.conftest import shared_path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "results.md"
RANSAC_DRAWS_HEAD = "| method | mAP5° RANSAC, mean ± sd |"
"""How the evaluator's table of RANSAC draws begins."""

# The table.md that `python -m experiments.results --only embedded-nn-ratio` made on 2026-12-17 (AMD EPYC):
# the embedded scene, NN-ratio, 4096 keypoints, byte for byte.
REAL_TABLE_MD = """\
**synthetic · nearest_neighbor**

| condition | (0.25m, 2°) | (0.5m, 5°) | (5m, 10°) | localized | median e_t, e_R |
|---|---|---|---|---|---|
| day | 100.0 | 100.0 | 100.0 | 10/10 | 0.002 m, 0.02° |
| night | 70.0 | 80.0 | 80.0 | 10/10 | 0.070 m, 0.50° |
| all | 85.0 | 90.0 | 90.0 | 20/20 | 0.022 m, 0.11° |
"""

# The table.md of `--only embedded-1024` on the same day: one night query without a pose.
REAL_TABLE_MD_1024 = """\
**synthetic · nearest_neighbor**

| condition | (0.25m, 2°) | (0.5m, 5°) | (5m, 10°) | localized | median e_t, e_R |
|---|---|---|---|---|---|
| day | 90.0 | 90.0 | 90.0 | 10/10 | 0.006 m, 0.03° |
| night | 50.0 | 50.0 | 50.0 | 9/10 | 11.426 m, 21.38° |
| all | 70.0 | 70.0 | 70.0 | 19/20 | 0.041 m, 0.21° |
"""


def registry() -> dict[str, results.Section]:
    return {s.name: s for s in results.sections()}


def doc_section(name: str) -> str:
    """The ``## `` section of docs/results.md whose first paragraph names ``--only name`` first."""
    first = re.compile(rf"^\(?(measured by )?`--only {re.escape(name)}`")
    found = [part for part in DOC.read_text().split("\n## ") if first.match(part.split("\n\n")[1])]
    assert len(found) == 1, f"docs/results.md: {len(found)} sections name `--only {name}`"
    return found[0]


def write_run(raw: Path, key: str, table_md: str) -> None:
    (raw / key).mkdir(parents=True)
    (raw / key / "table.md").write_text(table_md)


def test_list_prints_every_section_with_its_commands(capsys):
    assert results.main(["--list"]) == 0
    out = capsys.readouterr().out
    for section in results.sections():
        assert re.search(rf"^{re.escape(section.name)}: .* min on 2 CPU cores", out, re.M), section.name
        for step in section.steps:
            assert f"    {step.text()}\n" in out


def test_doc_and_registry_name_the_same_sections():
    named = set(re.findall(r"`--only ([a-z0-9][a-z0-9-]*)`", DOC.read_text()))
    assert named == set(registry()), f"only in the doc: {named - set(registry())}; only in the registry: " \
                                     f"{set(registry()) - named}"


def test_doc_shows_every_command_of_its_section():
    for name, section in registry().items():
        text = doc_section(name)
        for step in section.steps:
            assert step.text() in text, f"section {name}: `{step.text()}` is not in docs/results.md"


def test_commands_run_the_current_interpreter_from_the_repository(tmp_path, monkeypatch):
    seen = {}

    def fake_run(argv, cwd, stdout, stderr):
        seen.update(argv=argv, cwd=cwd)
        return type("Done", (), {"returncode": 0})()

    monkeypatch.setattr(results.subprocess, "run", fake_run)
    step = registry()["embedded-1024"].steps[0]
    results.run_step(registry()["embedded-1024"], step, tmp_path / "runs", tmp_path / "raw")
    assert seen["argv"][:3] == [results.sys.executable, "-m", "loc_pipeline.localize"]
    assert seen["argv"][4] == str(tmp_path / "runs" / "synthetic-1024") and seen["cwd"] == results.ROOT


def test_nn_ratio_table_from_a_real_table_md_is_the_doc_table(tmp_path):
    section = registry()["embedded-nn-ratio"]
    write_run(tmp_path, section.steps[0].key, REAL_TABLE_MD)
    table = section.render(section, tmp_path, tmp_path)
    assert table in doc_section("embedded-nn-ratio")
    assert table == "\n".join(REAL_TABLE_MD.splitlines()[2:])


def test_nn_ratio_row_from_a_real_table_md_is_the_doc_row(tmp_path):
    section = registry()["embedded-matchers"]
    write_run(tmp_path, "NN-ratio", REAL_TABLE_MD)
    one = results.Section("embedded-matchers", section.title, section.steps[:1], section.render, 0)
    head, rule, row = one.render(one, tmp_path, tmp_path).splitlines()
    assert row == "| NN-ratio | 100 / 100 / 100 | 70 / 80 / 80 |"
    assert "\n".join([head, rule, row]) in doc_section("embedded-matchers")


def test_1024_row_from_a_real_table_md_is_the_doc_row(tmp_path):
    section = registry()["embedded-1024"]
    write_run(tmp_path, section.steps[0].key, REAL_TABLE_MD_1024)
    table = section.render(section, tmp_path, tmp_path)
    assert table.splitlines()[-1] == "| NN-ratio | 90 / 90 / 90 | 50 / 50 / 50 (9/10 localized) |"
    assert table in doc_section("embedded-1024")


def test_rows_say_when_queries_got_no_pose():
    row = {"recall": ["81.6", "89.5", "100.0"], "localized": "37/38", "median": "0.1 m, 1°"}
    assert results_tables.recall_cell(row) == "81.6 / 89.5 / 100 (37/38 localized)"


def test_the_pooled_table_of_a_multi_split_run_is_reported():
    split = REAL_TABLE_MD.replace("synthetic · nearest_neighbor", "castle-P19/fold0").replace("70.0", "10.0")
    pooled = REAL_TABLE_MD.replace("synthetic · nearest_neighbor", "all 9 splits pooled")
    table = results_tables.main_table(split + "\n" + pooled)
    assert table.title == "all 9 splits pooled" and table.rows["night"]["recall"][0] == "70.0"
    with pytest.raises(results_tables.TableError, match="found 2"):
        results_tables.main_table(split + "\n" + split)


def test_evaluator_rows_are_kept_as_printed(tmp_path):
    from matchers.training.evaluate import markdown_table

    stats = {"precision": 0.9029, "recall": 0.3091, "fscore": 0.4605, "mAP5_ransac": 0.9352, "mAP20_ransac": 0.9745}
    (tmp_path / "ratio-mutual.stdout").write_text(markdown_table([("lecot", stats)], 108) + "\n")
    (tmp_path / "nn.stdout").write_text(markdown_table([("NN + RANSAC", {"mAP5_ransac": 0.3889})], 108) + "\n")
    section = registry()["castle-pose"]
    lines = section.render(section, tmp_path, tmp_path).splitlines()
    assert lines[2] == "| lecot | 90.29 | 30.91 | 46.05 | 93.52 | 97.45 | — | — |"
    assert lines[3] == "| NN + RANSAC | — | — | — | 38.89 | — | — | — |"
    assert lines[-1] == "108 pairs; values in %."


def test_a_draws_run_gives_its_rows_and_a_second_table_of_its_draws(tmp_path):
    """An evaluator run with --draws prints the main table and then the draws table; its main rows join the other
    runs' in the section's main table, and its draws rows go to a table of their own, header as printed."""
    from matchers.training.evaluate import draws_table, markdown_table

    one = {"mAP5_ransac": 0.5, "mAP5_ransac_draws": [0.5, 0.7, 0.6], "mAP20_ransac_draws": [0.6, 0.8, 0.7]}
    (tmp_path / "ratio-mutual.stdout").write_text(markdown_table([("lecot", {"mAP5_ransac": 0.9})], 10) + "\n")
    (tmp_path / "nn.stdout").write_text(markdown_table([("lecot", one)], 10) + "\n\n"
                                        + draws_table([("lecot", one)], 10) + "\n")
    steps = registry()["castle-pose"].steps
    draws_step = results.Step("nn", (*steps[-1].argv, "--draws", "3"))
    section = results.Section("x", "X", (*steps[:-1], draws_step), results_tables.render_evaluator_rows, 1)
    text = section.render(section, tmp_path, tmp_path)
    main, draws = text.split(RANSAC_DRAWS_HEAD)
    assert [line for line in main.splitlines() if line.startswith("| lecot")] == \
        ["| lecot | — | — | — | 90.00 | — | — | — |", "| lecot | — | — | — | 50.00 | — | — | — |"]
    assert draws.startswith(" range | mAP20° RANSAC, mean ± sd | headroom closed (mean) |\n|---|---|---|---|---|\n")
    assert "| lecot | 60.00 ± 10.00 | 50.00–70.00 | 70.00 ± 10.00 | — |" in draws
    assert "10 pairs, 3 RANSAC draws each" in draws
    (tmp_path / "prosac.stdout").write_text(markdown_table([("oanet", one)], 10, "prosac") + "\n\n"
                                            + draws_table([("oanet", one)], 10, "prosac") + "\n")
    prosac_step = results.Step("prosac", (*steps[-1].argv, "--estimator", "prosac", "--draws", "3"))
    section = results.Section("x", "X", (*steps[:-1], draws_step, prosac_step), results_tables.render_evaluator_rows, 1)
    text = section.render(section, tmp_path, tmp_path)
    assert "| oanet, PROSAC | — | — | — | 50.00 |" in text.split(RANSAC_DRAWS_HEAD)[0]
    ransac_draws, prosac_draws = text.split("| method | mAP5° PROSAC, mean")
    assert "| oanet |" not in ransac_draws.split(RANSAC_DRAWS_HEAD)[1]
    assert "| oanet | 60.00 ± 10.00 |" in prosac_draws and "3 PROSAC draws each" in prosac_draws


def test_each_cut_sweep_table_is_kept_under_its_run(tmp_path):
    from experiments.cut_sweep import sweep_table

    row = {"precision": 0.5, "recall": 0.25, "kept": 12.0, "mAP5_ransac": 0.5, "mAP20_ransac": 0.6}
    section = registry()["cuts"]
    sweeps = [s for s in section.steps if s.argv[0] == "experiments.cut_sweep"]
    assert {s.key for s in sweeps} >= {"hard20 lecot:logit", "kitti2_val_v3 oanet"}
    for step in sweeps:
        (tmp_path / f"{step.key}.stdout").write_text(sweep_table({1.0: row}, step.argv[2], 80, 1) + "\n")
    text = section.render(section, tmp_path, tmp_path)
    assert text.startswith("**hard20 lecot:logit**\n\n| lecot:logit, cut |")
    assert "| 1 | 50.00 | 25.00 | 12.0 | 50.00 | 50.00–50.00 | 60.00 | 50.00 |" in text
    assert text.count("80 pairs, 1 RANSAC draw each") == len(sweeps)
    (tmp_path / f"{sweeps[0].key}.stdout").write_text("crashed\n")
    with pytest.raises(results_tables.TableError, match="no cut_sweep table"):
        section.render(section, tmp_path, tmp_path)


def test_amp_lines_become_the_doc_row(tmp_path):
    (tmp_path / "amp.stdout").write_text(
        "LeCoT, N = 2000, 1 thread(s): fp32 606 ms, bf16 autocast 327 ms (1.85x)\n"
        "decisions agree on 91.76 % of 40000 candidates over 20 pairs of kitti2_val.h5; in the worst pair 18.3 % "
        "differ\n")
    section = registry()["lecot-bf16"]
    row = section.render(section, tmp_path, tmp_path).splitlines()[-1]
    assert row in doc_section("lecot-bf16")


def test_south_building_queries_are_every_25th_image_from_the_13th_with_the_scaled_camera(tmp_path):
    images = sorted(p.name for p in shared_path("data", "train", "south-building", "images").iterdir())
    results.write_south_queries(tmp_path)
    lines = [line.split() for line in (tmp_path / "south-queries.txt").read_text().splitlines()]
    assert [line[0] for line in lines] == [images[i] for i in (12, 37, 62, 87, 112)]
    assert {tuple(line[1:]) for line in lines} == {("SIMPLE_RADIAL", "1200", "900", "999.875", "600", "450",
                                                    "-0.0204997")}


def test_a_section_without_its_data_is_skipped(tmp_path, capsys):
    section = results.Section("x", "X", registry()["castle-pose"].steps, results_tables.render_evaluator_rows, 1,
                              needs=("../no-such-folder/data",))
    text = results.run_section(section, tmp_path)
    assert "skipped: ../no-such-folder/data is absent" in text
    assert not (tmp_path / "raw").exists()


def test_unknown_sections_and_a_missing_out_are_refused(tmp_path, capsys):
    assert results.main(["--only", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown section(s) nope" in capsys.readouterr().err
    assert results.main(["--only", "dumps"]) == 2
    assert "--out DIR is required" in capsys.readouterr().err


def test_results_md_is_written_only_into_out(tmp_path, monkeypatch):
    empty = results.Section("empty", "A section without commands", (), results.tables.render_placeholder, 0,
                            note="nothing to run")
    monkeypatch.setattr(results, "sections", lambda: [empty])
    monkeypatch.chdir(tmp_path)
    assert results.main(["--only", "empty", "--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")]) == 0
    text = (tmp_path / "o" / "results.md").read_text()
    assert "## A section without commands" in text and "`--only empty`" in text and "(nothing to run)" in text
    assert {p.name for p in tmp_path.iterdir()} <= {"o", "r"}, "nothing written outside --out and --runs"


@pytest.mark.slow
def test_embedded_nn_ratio_section_regenerates_the_doc_table(tmp_path):
    """The real run (3–5 min on 2 cores): recall and localized counts as in the doc (medians may differ by CPU)."""
    assert results.main(["--only", "embedded-nn-ratio", "--out", str(tmp_path), "--runs", str(tmp_path / "runs")]) == 0
    made = results_tables.main_table((tmp_path / "results.md").read_text())
    shown = results_tables.main_table(doc_section("embedded-nn-ratio"))
    assert {c: (r["recall"], r["localized"]) for c, r in made.rows.items()} == \
           {c: (r["recall"], r["localized"]) for c, r in shown.rows.items()}
