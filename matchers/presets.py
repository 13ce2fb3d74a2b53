"""The named matcher configurations, in one table: what ``--matcher NAME``, a config file's ``matcher: {name:
NAME}`` and hloc's ``match_features`` (through :func:`matchers.register_with_hloc`) run.

A matcher module's own name is its recommended configuration, its class's ``default_conf``: ``lecot`` is
``{"name": "lecot"}``, and so are ``oanet``, ``cne`` and ``AdaLAM``. A variant names the keys it changes from that
default, and nothing else. ``nearest_neighbor`` alone is hloc's (the mutual check, no ratio test, as
``NN-mutual``); ``NN-ratio`` adds hloc's ratio test and is the pipeline's default matcher.
"""
from __future__ import annotations

import copy

from .protocol import RATIO_THRESHOLD, WIDE_RATIO_THRESHOLD

WIDE_CANDIDATES = {"ratio_threshold": WIDE_RATIO_THRESHOLD, "do_mutual_check": False}
"""The pruners' default candidates: every 1-NN match up to the loose ratio, no mutual check."""

NN_RATIO_CANDIDATES = {"ratio_threshold": RATIO_THRESHOLD, "do_mutual_check": True}
"""The candidates of the ``*-ratio`` variants: the matches hloc's NN-ratio keeps (ratio test both ways, mutual)."""

EVERY_1NN = {"ratio_threshold": None, "do_mutual_check": False}
"""The candidates of the ``*-paper`` variants: every 1-NN match, as the networks' papers feed them."""

CANDIDATE_KINDS = {"wide": WIDE_CANDIDATES, "ratio-mutual": NN_RATIO_CANDIDATES, "nn": EVERY_1NN}
"""The three kinds of candidates the bundled weights are trained for, by the names the dumps, the trainer and the
evaluator use (``--candidates``)."""

PAPER_RULES = {**EVERY_1NN, "small_input": "none", "ransac": None}
"""The papers' protocol: every 1-NN match, no matches for a pair with too few for the network, no post-step."""

PRESETS: dict[str, dict] = {
    "NN-ratio": {"name": "nearest_neighbor", "ratio_threshold": RATIO_THRESHOLD},
    "NN-mutual": {"name": "nearest_neighbor"},
    "AdaLAM": {"name": "adalam"},
    "lecot": {"name": "lecot"},
    "oanet": {"name": "oanet"},
    "cne": {"name": "cne"},
    "lecot-ratio": {"name": "lecot", **NN_RATIO_CANDIDATES, "ransac": None, "prosac_order": "decision"},
    "oanet-ratio": {"name": "oanet", **NN_RATIO_CANDIDATES, "ransac": None},
    "cne-ratio": {"name": "cne", **NN_RATIO_CANDIDATES, "ransac": None},
    "lecot-paper": {"name": "lecot", **PAPER_RULES, "decision": "residual", "prosac_order": "decision"},
    "oanet-paper": {"name": "oanet", **PAPER_RULES},
    "cne-paper": {"name": "cne", **PAPER_RULES},
}
"""Every named matcher section. ``lecot``, ``oanet``, ``cne``: the network on the wide candidates (every 1-NN match
up to ratio 0.95, no mutual check) with the side cues its bundled file records, then PROSAC in the network's order.
``*-ratio``: the network prunes NN-ratio's matches, no post-step. ``*-paper``: the papers' protocol
(:data:`PAPER_RULES`; LeCoT keeps a candidate by its residual to ê alone). ``AdaLAM``: kornia's AdaLAM filter of
every 1-NN match, no weights."""


PRUNER_PRESETS = tuple(name for name, section in PRESETS.items() if section["name"] in ("lecot", "oanet", "cne"))
"""The presets of the learned pruners, which the evaluator, the trainer and the benchmarks take by name."""


def preset(name: str) -> dict:
    """A copy of preset ``name``'s matcher section (``{'name': module, **keys}``); KeyError for an unknown name."""
    return copy.deepcopy(PRESETS[name])


def hloc_name(name: str) -> str:
    """The module name hloc's ``dynamic_load`` finds preset ``name`` under: lower case, ``-`` as ``_``."""
    return name.lower().replace("-", "_")
