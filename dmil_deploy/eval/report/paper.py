"""The published numbers the report's tables stand beside: the paper's Table 1 (Meta-world) and Table 2 (Kitchen),
and FIST's own README; and the Kitchen splits, in the order the Kitchen table lists them."""

from __future__ import annotations

from dmil_deploy.envs.kitchen.suites import SUITES as KITCHEN_SUITES
from dmil_deploy.envs.kitchen.suites import VALIDATION_SUITES as KITCHEN_VALIDATION

PAPER = {  # Table 1 of the paper (K=3): 1-shot / 3-shot success
    "DMIL (paper)": {
        "ML10/train": (0.775, 0.949),
        "ML10/test": (0.396, 0.710),
        "ML45/train": (0.590, 0.859),
        "ML45/test": (0.376, 0.640),
    },
    "MIL (paper)": {
        "ML10/train": (0.776, 0.869),
        "ML10/test": (0.361, 0.689),
        "ML45/train": (0.584, 0.745),
        "ML45/test": (0.205, 0.510),
    },
    "OptionGAIL (paper)": {
        "ML10/train": (0.455, 0.952),
        "ML10/test": (0.241, 0.640),
        "ML45/train": (0.506, 0.715),
        "ML45/test": (0.220, 0.481),
    },
}
COLUMNS = ["ML10/train", "ML10/test", "ML45/train", "ML45/test"]

PAPER_KITCHEN = {  # Table 2 of the paper (K=4): sub-tasks completed per episode, mean ± std, on each unseen task
    "FIST-no-FT (paper)": {
        "Kitchen-TopBurner": "2.0±0.0",
        "Kitchen-Microwave": "0.0±0.0",
        "Kitchen-Kettle": "1.0±0.0",
        "Kitchen-SlideCabinet": "2.0±0.0",
    },
    "SPiRL (paper)": {
        "Kitchen-TopBurner": "2.1±0.48",
        "Kitchen-Microwave": "2.3±0.49",
        "Kitchen-Kettle": "1.9±0.29",
        "Kitchen-SlideCabinet": "3.3±0.38",
    },
    "DMIL (paper)": {
        "Kitchen-TopBurner": "1.5±0.48",
        "Kitchen-Microwave": "2.35±0.39",
        "Kitchen-Kettle": "3.15±0.22",
        "Kitchen-SlideCabinet": "2.95±0.44",
    },
}

FIST_KITCHEN = {  # FIST with its future-state conditioning and fine-tuning, from its README (its own evaluator and
    # demonstration count, so not the paper's protocol); the paper's FIST row is FIST-no-FT
    "FIST (its README)": {
        "Kitchen-TopBurner": "3.6",
        "Kitchen-Microwave": "2.3",
        "Kitchen-Kettle": "3.5",
        "Kitchen-SlideCabinet": "4.0",
    },
}

KITCHEN_SPLITS = {**KITCHEN_SUITES, **KITCHEN_VALIDATION}  # the paper's four, then the validation splits
