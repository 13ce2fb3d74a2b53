"""hloc's own ``match_features`` runs what ``--matcher NAME`` runs: the same matches.h5 from the same features.

hloc is not on PyPI, so the test writes a stand-in package ``hloc`` that does what hloc's code does where it touches
a matcher: ``utils.base_model`` (its BaseModel, a shallow merge of ``default_conf``, and ``dynamic_load``, one
BaseModel subclass per module of ``hloc.matchers``), ``match_features.main`` (pairs deduplicated, the model built
from ``conf['model']``, every dataset of both images' feature groups as float tensors through a DataLoader,
``image0``/``image1`` tensors of the image size, ``matches0`` written as int16 and ``matching_scores0`` as float16
under ``names_to_pair``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from loc_pipeline import config, extract, match, pairs

ROOT = Path(__file__).resolve().parents[1]

BASE_MODEL = '''
import inspect
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, f"missing key {key} in data"
        return self._forward(data)

    @abstractmethod
    def _init(self, conf): ...

    @abstractmethod
    def _forward(self, data): ...


def dynamic_load(root, model):
    module = __import__(f"{root.__name__}.{model}", fromlist=[""])
    classes = [c for _, c in inspect.getmembers(module, inspect.isclass)
               if c.__module__ == module.__name__ and issubclass(c, BaseModel)]
    assert len(classes) == 1, classes
    return classes[0]
'''

MATCH_FEATURES = '''
from pathlib import Path

import h5py
import torch

from . import matchers
from .utils.base_model import dynamic_load


def names_to_pair(name0, name1, separator="/"):
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


class FeaturePairsDataset(torch.utils.data.Dataset):
    def __init__(self, pairs, features):
        self.pairs, self.features = pairs, features

    def __getitem__(self, idx):
        data = {}
        with h5py.File(self.features, "r") as f:
            for i, name in enumerate(self.pairs[idx]):
                group = f[name]
                for key, value in group.items():
                    data[f"{key}{i}"] = torch.from_numpy(value.__array__()).float()
                data[f"image{i}"] = torch.empty((1,) + tuple(group["image_size"])[::-1])
        return data

    def __len__(self):
        return len(self.pairs)


@torch.no_grad()
def main(conf, pairs, features, matches):
    listed = [tuple(line.split()) for line in Path(pairs).read_text().splitlines() if line.strip()]
    unique = []
    for a, b in listed:
        if (a, b) not in unique and (b, a) not in unique:
            unique.append((a, b))
    model = dynamic_load(matchers, conf["model"]["name"])(conf["model"]).eval()
    loader = torch.utils.data.DataLoader(FeaturePairsDataset(unique, features), batch_size=1, shuffle=False)
    with h5py.File(matches, "a") as out:
        for idx, data in enumerate(loader):
            pred = model(data)
            group = out.create_group(names_to_pair(*unique[idx]))
            group.create_dataset("matches0", data=pred["matches0"][0].short().numpy())
            group.create_dataset("matching_scores0", data=pred["matching_scores0"][0].half().numpy())
    return matches
'''


def stand_in_hloc(root: Path) -> Path:
    """The stand-in ``hloc`` package under ``root`` (see the module docstring)."""
    package = root / "hloc"
    (package / "utils").mkdir(parents=True)
    (package / "matchers").mkdir()
    for init in (package, package / "utils", package / "matchers"):
        (init / "__init__.py").write_text("")
    (package / "utils" / "base_model.py").write_text(BASE_MODEL)
    (package / "match_features.py").write_text(MATCH_FEATURES)
    return root


PRESETS = ["lecot", "oanet", "cne", "lecot-ratio", "oanet-paper"]


@pytest.fixture(scope="module")
def town_features(small_town, tmp_path_factory) -> tuple[Path, Path]:
    """Features of four database images of the small town (the CLI's extraction at 2048 keypoints) and their six
    pairs."""
    out = tmp_path_factory.mktemp("hloc")
    image_dir = small_town / "images_upright"
    names = sorted(str(p.relative_to(image_dir)) for p in (image_dir / "db").glob("*.jpg"))[:4]
    conf = config.load(overrides=["extract.max_keypoints=2048"])["extract"]
    features = extract.main({k: v for k, v in conf.items() if k != "backend"}, image_dir, out / "features.h5", names)
    return features, pairs.exhaustive(out / "pairs.txt", names)


THREADS = 1
"""Torch threads of both runs: the networks' rounding, hence a decision at a threshold, depends on the count."""


@pytest.fixture(scope="module")
def hloc_matches(town_features, tmp_path_factory) -> dict[str, Path]:
    """hloc's ``match_features`` with ``{'name': hloc_name(PRESET)}`` for every preset, in one process that imports
    the stand-in hloc and registers the matchers (``matchers.register_with_hloc``)."""
    from matchers.presets import hloc_name
    features, pairs_path = town_features
    root = stand_in_hloc(tmp_path_factory.mktemp("checkout"))
    out = {preset: root / f"{hloc_name(preset)}.h5" for preset in PRESETS}
    script = textwrap.dedent(f"""
        import torch
        torch.set_num_threads({THREADS})
        import matchers
        assert matchers.register_with_hloc()
        from hloc import match_features
        for name, out in {[(hloc_name(p), str(path)) for p, path in out.items()]!r}:
            match_features.main({{"output": "matches", "model": {{"name": name}}}}, {str(pairs_path)!r},
                                {str(features)!r}, out)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), str(ROOT)])}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    return out


@pytest.mark.parametrize("preset", PRESETS)
def test_hloc_match_features_writes_the_matches_of_the_cli_preset(preset, town_features, hloc_matches, tmp_path):
    """hloc's ``{'name': NAME}`` (a preset's hloc name: ``lecot_ratio`` for lecot-ratio) and the match stage under
    ``--matcher NAME`` keep the same matches with the same scores on every pair (hloc stores int16 and float16)."""
    features, pairs_path = town_features
    conf = config.load(matcher=preset)["matcher"]
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        ours = match.main(conf, pairs_path, features, tmp_path / "ours.h5")
    finally:
        torch.set_num_threads(threads)
    with h5py.File(ours, "r") as a, h5py.File(hloc_matches[preset], "r") as b:
        keys = sorted(f"{k}/{k1}" for k in b for k1 in b[k])
        assert len(keys) == 6
        kept = 0
        for key in keys:
            np.testing.assert_array_equal(a[key]["matches0"][()], b[key]["matches0"][()].astype(np.int32), key)
            np.testing.assert_array_equal(a[key]["matching_scores0"][()].astype(np.float16),
                                          b[key]["matching_scores0"][()], key)
            kept += int((a[key]["matches0"][()] > -1).sum())
        assert kept > 0, "the pairs keep matches"
        made_by = json.loads(a.attrs["config"])["matcher"]
    assert {k: v for k, v in made_by.items() if k in conf} == conf


def test_hloc_lecot_ratio_runs_the_variant(hloc_matches):
    """The lecot-ratio file differs from lecot's: hloc's ``lecot_ratio`` really runs the variant."""
    with h5py.File(hloc_matches["lecot"], "r") as a, h5py.File(hloc_matches["lecot-ratio"], "r") as b:
        differ = [k for k in a for k1 in a[k]
                  if not np.array_equal(a[k][k1]["matches0"][()], b[k][k1]["matches0"][()])]
    assert differ
