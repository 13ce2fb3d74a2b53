"""experiments.average: a uniform weight average of checkpoints from one start, in export's layout, that the
matchers and ``train --init`` read; mismatched files are refused by name."""
import pytest
import torch

import matchers
from matchers.nets import LeCoTNet
from matchers.side import num_channels

from experiments.average import AverageError, average, main

ALL = ["ratio", "mutual", "scale", "orientation"]


def checkpoint(path, seed, side=ALL, exported=False):
    torch.manual_seed(seed)
    net = LeCoTNet(side_channels=num_channels(side))
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-1, 1)
            m.num_batches_tracked.fill_(seed + 1)
    state = net.state_dict()
    ck = {"state_dict": state, "meta": {"side": list(side)}} if exported else \
        {"state_dict": state, "side": list(side), "iteration": seed}
    torch.save(ck, path)
    return state


def test_the_average_is_the_element_wise_mean_and_the_matcher_loads_it(tmp_path):
    states = [checkpoint(tmp_path / f"{i}.pth", i, exported=i == 2) for i in range(3)]
    info = average([tmp_path / f"{i}.pth" for i in range(3)], tmp_path / "soup.pth", fp32=True)
    assert info["side"] == ALL and len(info["average_of"]) == 3
    soup = torch.load(tmp_path / "soup.pth", weights_only=False)["state_dict"]
    for key, value in soup.items():
        if value.is_floating_point():
            expected = sum(s[key].double() for s in states) / 3
            assert torch.allclose(value.double(), expected, atol=1e-6), key
        else:
            assert torch.equal(value, states[0][key]), key
    m = matchers.get("lecot")({"weights": str(tmp_path / "soup.pth"), "prosac_order": "decision"})
    assert m.side == tuple(ALL) and m.net.side_channels == 5


def test_fp16_by_default_like_export(tmp_path):
    for i in range(2):
        checkpoint(tmp_path / f"{i}.pth", i)
    average([tmp_path / "0.pth", tmp_path / "1.pth"], tmp_path / "soup.pth")
    soup = torch.load(tmp_path / "soup.pth", weights_only=False)
    floats = [v for v in soup["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert soup["meta"]["dtype"] == "float16"


def test_other_cues_other_shapes_one_file_and_unreadable_files_are_refused_by_name(tmp_path):
    checkpoint(tmp_path / "a.pth", 0)
    checkpoint(tmp_path / "b.pth", 1, side=["ratio", "mutual", "scale"])
    with pytest.raises(AverageError, match=r"b\.pth: side cues"):
        average([tmp_path / "a.pth", tmp_path / "b.pth"], tmp_path / "soup.pth")
    state = checkpoint(tmp_path / "c.pth", 2)
    key = next(k for k, v in state.items() if v.is_floating_point())
    torch.save({"state_dict": {**state, key: torch.zeros(1)}, "side": ALL}, tmp_path / "c.pth")
    with pytest.raises(AverageError, match=rf"c\.pth: '{key}' has shape"):
        average([tmp_path / "a.pth", tmp_path / "c.pth"], tmp_path / "soup.pth")
    torch.save({"state_dict": {k: v for k, v in state.items() if k != key}, "side": ALL}, tmp_path / "d.pth")
    with pytest.raises(AverageError, match=r"d\.pth: its tensors differ.*missing"):
        average([tmp_path / "a.pth", tmp_path / "d.pth"], tmp_path / "soup.pth")
    with pytest.raises(AverageError, match="at least two"):
        average([tmp_path / "a.pth"], tmp_path / "soup.pth")
    (tmp_path / "e.pth").write_text("not a checkpoint")
    with pytest.raises(AverageError, match=r"e\.pth: cannot be read"):
        average([tmp_path / "a.pth", tmp_path / "e.pth"], tmp_path / "soup.pth")
    assert not (tmp_path / "soup.pth").exists()


def test_the_command_line_exits_2_naming_the_file(tmp_path, capsys):
    checkpoint(tmp_path / "a.pth", 0)
    torch.save({"weights": {}, "side": ALL}, tmp_path / "b.pth")
    with pytest.raises(SystemExit) as e:
        main(["--model", "lecot", "--ckpts", str(tmp_path / "a.pth"), str(tmp_path / "b.pth"),
              "--out", str(tmp_path / "soup.pth")])
    assert e.value.code == 2 and "b.pth: its tensors differ" in capsys.readouterr().err
