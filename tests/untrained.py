"""Matcher confs for the tests that run a pruner on untrained weights (``weights: random``)."""
from matchers.presets import PAPER_RULES

PAPER = PAPER_RULES
"""The papers' protocol: every 1-NN match, no matches for a set too small for the network, no post-step."""


def untrained(name: str, *sections: dict, **keys) -> dict:
    """The conf of pruner ``name`` on random weights with the keys of ``sections`` and ``keys``, later ones first:
    LeCoT's PROSAC order is its decision's, since a fitted order lives in a weights file."""
    conf = {"weights": "random", **({"prosac_order": "decision"} if name == "lecot" else {})}
    for section in sections:
        conf.update(section)
    return {**conf, **keys}
