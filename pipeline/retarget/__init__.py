"""Contact-preserving retargeting of a sequence onto another object of its category (FACTS §4)."""

from .config import ConfigError, RetargetConfig, Weights
from .gate import gate_reasons
from .optimise import TERMS, PairProblem, PairSolution, solve
from .pairs import RetargetItem, RetargetResult, correspondence_for, motion_metrics, pair_item, retarget

__all__ = ["ConfigError", "RetargetConfig", "Weights", "gate_reasons", "TERMS", "PairProblem", "PairSolution",
           "solve", "RetargetItem", "RetargetResult", "correspondence_for", "motion_metrics", "pair_item", "retarget"]
