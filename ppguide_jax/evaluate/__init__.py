"""Evaluation as a library: the methods as data (``methods``), the evaluator over (checkpoint,
item) (``evaluator``), the sweep's grid (named ``Cells``), evaluator keys, call shape and paired
episode keys (``grid``) and the run config's ``eval`` section (``section.EvalConfig``)."""
from ppguide_jax.evaluate.evaluator import GuideItem, make_evaluator, policy_args
from ppguide_jax.evaluate.grid import (TEST_SPLIT, VAL_SPLIT, Cell, Cells, EvaluatorKey, call_shape, episode_keys,
                                       evaluator_key, method_cells, method_episodes)
from ppguide_jax.evaluate.methods import METHODS, PAPER_METHODS, TABLE_METHODS, Method, get_method
from ppguide_jax.evaluate.section import EvalConfig

__all__ = ["METHODS", "PAPER_METHODS", "TABLE_METHODS", "TEST_SPLIT", "VAL_SPLIT", "Cell", "Cells", "EvalConfig", "EvaluatorKey", "GuideItem",
           "Method", "call_shape", "episode_keys",
           "evaluator_key", "get_method", "make_evaluator", "method_cells", "method_episodes", "policy_args"]
