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
