"""loc_pipeline.compare: two runs' shares of queries within a threshold and their paired interval."""
from __future__ import annotations

from pathlib import Path

from loc_pipeline import compare


def write_run(root: Path, errors: dict[str, tuple[str, float, float]]) -> Path:
    (root / "split").mkdir(parents=True)
    lines = ["name,condition,error_t_m,error_R_deg"] + [f"{n},{c},{t},{r}" for n, (c, t, r) in errors.items()]
    (root / "split" / "errors.csv").write_text("\n".join(lines) + "\n")
    return root


def test_a_run_better_on_many_queries_is_beyond_noise_and_one_query_is_not(tmp_path, capsys):
    good = {f"q{i}": ("night", 0.1, 1.0) for i in range(40)}
    bad = {f"q{i}": ("night", 0.1 if i < 10 else 3.0, 1.0) for i in range(40)}
    one = {**good, "q0": ("night", 3.0, 1.0)}
    a, b, c = write_run(tmp_path / "a", good), write_run(tmp_path / "b", bad), write_run(tmp_path / "c", one)
    rows = {r["condition"]: r for r in compare.compare(a, b, 0.25, 2.0)}
    assert rows["night"]["a"] == 1.0 and rows["night"]["b"] == 0.25 and rows["night"]["excludes_zero"]
    rows = {r["condition"]: r for r in compare.compare(a, c, 0.25, 2.0)}
    assert abs(rows["night"]["mean"] - 1 / 40) < 1e-12 and not rows["night"]["excludes_zero"]
    assert compare.main([str(a), str(b)]) == 0 and "| night | 40 | 100.0 | 25.0 | +75.0 |" in capsys.readouterr().out
    d = write_run(tmp_path / "d", {"other": ("day", 0.1, 1.0)})
    assert compare.main([str(a), str(d)]) == 2 and "other queries" in capsys.readouterr().err
    assert compare.main([str(a), str(tmp_path / "none")]) == 2


def test_scenes_given_with_pair_are_pooled_query_by_query(tmp_path, capsys):
    """Two scenes whose queries share names stay apart: 20 + 20 queries, A ahead on 10 of the second's."""
    same = {f"q{i}": ("night", 0.1, 1.0) for i in range(20)}
    worse = {f"q{i}": ("night", 0.1 if i >= 10 else 3.0, 1.0) for i in range(20)}
    a1, b1 = write_run(tmp_path / "a1", same), write_run(tmp_path / "b1", same)
    a2, b2 = write_run(tmp_path / "a2", same), write_run(tmp_path / "b2", worse)
    rows = {r["condition"]: r for r in compare.compare(a1, b1, 0.25, 2.0, more=[(a2, b2)])}
    assert rows["night"]["queries"] == 40 and rows["night"]["b"] == 0.75
    assert abs(rows["night"]["mean"] - 0.25) < 1e-12 and rows["night"]["excludes_zero"]
    assert compare.main([str(a1), str(b1), "--pair", str(a2), str(b2)]) == 0
    out = capsys.readouterr().out
    assert "| night | 40 | 100.0 | 75.0 | +25.0 |" in out and f"B: {b2}" in out
    c2 = write_run(tmp_path / "c2", {"other": ("night", 0.1, 1.0)})
    assert compare.main([str(a1), str(b1), "--pair", str(a2), str(c2)]) == 2
    assert str(c2) in capsys.readouterr().err
