"""Evaluation as a library: the methods as data (``methods``), the evaluator over (checkpoint,
item) (``evaluator``) and the sweep's grid, call shape and paired episode keys (``grid``)."""
from ppguide_jax.evaluate.evaluator import GuideItem, make_evaluator, policy_args
from ppguide_jax.evaluate.grid import TEST_SPLIT, VAL_SPLIT, call_shape, episode_keys, evaluator_key, method_cells, method_episodes
from ppguide_jax.evaluate.methods import METHODS, PAPER_METHODS, TABLE_METHODS, Method, get_method

__all__ = ["METHODS", "PAPER_METHODS", "TABLE_METHODS", "TEST_SPLIT", "VAL_SPLIT", "GuideItem", "Method", "call_shape", "episode_keys",
           "evaluator_key", "get_method", "make_evaluator", "method_cells", "method_episodes", "policy_args"]
