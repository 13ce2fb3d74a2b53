"""experiments.adalam_eval: AdaLAM on a dump pair, scored as the evaluator scores a matcher."""
from loc_pipeline import dump
from matchers.adalam import AdaLAM
from matchers.training.data import read_pairs, write_pairs

from experiments import adalam_eval
from tests.conftest import FOUNTAIN_PAIR as PAIR, fountain, single_thread  # noqa: F401  (fixtures, found by name)


def test_the_dump_evaluation_rebuilds_the_matchers_inputs(fountain, tmp_path, capsys):
    """AdaLAM on a dump pair (calibrated coordinates and side cues only) keeps what the matcher keeps on the
    features it was dumped from, up to the image size (2·c instead of the true size)."""
    views = dump.load_strecha(fountain["scene"]).views
    a, b = (next(v for v in views if v.name.endswith(name)) for name in PAIR)
    write_pairs(tmp_path / "d.h5", [dump.make_pair(a, b, *fountain["feats"])])
    mask = adalam_eval.adalam_mask(read_pairs(tmp_path / "d.h5")[0], dict(AdaLAM.default_conf))
    matcher = AdaLAM()(fountain["data"])["matches0"][0].numpy() > -1
    assert (mask & matcher).sum() / (mask | matcher).sum() > 0.95
    assert adalam_eval.main(["--data", str(tmp_path / "d.h5")]) == 0
    printed = capsys.readouterr().out
    assert "| AdaLAM + RANSAC |" in printed and "| NN-ratio(0.8, mutual) + RANSAC |" in printed
    assert f"AdaLAM keeps {mask.sum():.1f}" in printed
    assert adalam_eval.main(["--data", str(tmp_path / "d.h5"), "--estimator", "prosac"]) == 0
    printed = capsys.readouterr().out
    assert "| AdaLAM + PROSAC |" in printed and "| NN-ratio(0.8, mutual) + PROSAC |" in printed
    assert "Pose by PROSAC" in printed and "+ RANSAC" not in printed
    pairs = read_pairs(tmp_path / "d.h5")
    one = adalam_eval.evaluate_adalam(pairs, dict(AdaLAM.default_conf), "prosac")[0]
    many = adalam_eval.evaluate_adalam(pairs, dict(AdaLAM.default_conf), "prosac", draws=3)[0]
    assert len(many["ransac_draws"]) == 2 and "ransac_draws" not in one  # draw 0 is the row's own, as a baseline's
    assert (many["err_q_ransac"], many["err_t_ransac"]) == (one["err_q_ransac"], one["err_t_ransac"])
