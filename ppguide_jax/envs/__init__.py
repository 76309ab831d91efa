"""MJX tasks with a floating parallel-jaw gripper, one file each, and their registry.

    env = make_env("square", episode_length=200)
    state = jax.jit(env.reset)(jax.random.key(0))
    state = jax.jit(env.step)(state, jnp.zeros(env.action_size))

Names ending in ``_d1`` / ``_d2`` are the wider-randomisation variants (MimicGen's D1 / D2).
Each task file also holds its scripted expert (``EXPERT``, see base.py):

    expert = get_expert("square")
    expert_state = expert.init(state)
    expert_state, action = expert.step(expert_state, state, key, noise_std)
"""
from __future__ import annotations

import re
from typing import Any, Callable, NamedTuple

import ml_collections

from ppguide_jax.envs import (base, coffee, coffee_prep, fork, kitchen, mug_cleanup, square, stack, stack_three,
                              transport)
from ppguide_jax.envs.base import Expert, ExpertState, GripperEnv


class _Entry(NamedTuple):
  env_class: type
  config_fn: Callable[[], ml_collections.ConfigDict]


_REGISTRY: dict[str, _Entry] = {
    "square": _Entry(square.Square, square.default_config),
    "square_bimodal": _Entry(square.SquareBimodal, square.bimodal_config),
    "stack": _Entry(stack.Stack, stack.default_config),
    "stack_d1": _Entry(stack.Stack, stack.d1_config),
    "stack_three": _Entry(stack_three.StackThree, stack_three.default_config),
    "stack_three_d1": _Entry(stack_three.StackThree, stack_three.d1_config),
    "transport": _Entry(transport.Transport, transport.default_config),
    "coffee": _Entry(coffee.Coffee, coffee.default_config),
    "coffee_d2": _Entry(coffee.Coffee, coffee.d2_config),
    "coffee_prep": _Entry(coffee_prep.CoffeePrep, coffee_prep.default_config),
    "coffee_prep_d1": _Entry(coffee_prep.CoffeePrep, coffee_prep.d1_config),
    "mug_cleanup": _Entry(mug_cleanup.MugCleanup, mug_cleanup.default_config),
    "mug_cleanup_d1": _Entry(mug_cleanup.MugCleanup, mug_cleanup.d1_config),
    "kitchen": _Entry(kitchen.Kitchen, kitchen.default_config),
    "kitchen_d1": _Entry(kitchen.Kitchen, kitchen.d1_config),
    # Physics-free positive control: one early choice decides the outcome (envs/fork.py).
    "fork": _Entry(fork.Fork, fork.default_config),
}


def list_envs() -> list[str]:
  """Names of the registered tasks (variants included)."""
  return sorted(_REGISTRY)


def _entry(name: str) -> _Entry:
  if name not in _REGISTRY:
    import difflib
    close = difflib.get_close_matches(str(name), list_envs(), n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"unknown env {name!r}{hint}; valid names: {list_envs()}")
  return _REGISTRY[name]


def get_default_config(name: str) -> ml_collections.ConfigDict:
  """Returns a fresh default config of task ``name``.

  Raises:
    ValueError: listing the valid names, for an unknown task.
  """
  return _entry(name).config_fn()


def make_env(name: str, **overrides: Any) -> GripperEnv:
  """Builds task ``name`` with config ``overrides`` (dotted keys reach nested fields).

  Raises:
    ValueError: for an unknown name (listing the valid ones) or an unknown override key (naming it).
  """
  entry = _entry(name)
  config = base.apply_overrides(entry.config_fn(), overrides, name)
  return entry.env_class(config)


# The scripted expert of each task; variants like ``stack_d1`` share their task's.
_EXPERTS: dict[str, Expert] = {
    "square": square.EXPERT,
    "square_bimodal": square.EXPERT,  # reads the episode's mode from the state's info
    "stack": stack.EXPERT,
    "stack_three": stack_three.EXPERT,
    "transport": transport.EXPERT,
    "coffee": coffee.EXPERT,
    "coffee_prep": coffee_prep.EXPERT,
    "mug_cleanup": mug_cleanup.EXPERT,
    "kitchen": kitchen.EXPERT,
    "fork": fork.EXPERT,  # the physics-free control's
}


def list_experts() -> list[str]:
  """Names of the tasks that have a scripted expert."""
  return sorted(_EXPERTS)


def get_expert(name: str) -> Expert:
  """Returns the scripted expert of task ``name`` (variants like ``stack_d1`` share their task's).

  Raises:
    ValueError: listing the valid names, for an unknown task.
  """
  task = re.sub(r"_d\d+$", "", name)
  if task not in _EXPERTS:
    raise ValueError(f"no expert for task {name!r}; valid names: {list_experts()}")
  return _EXPERTS[task]


__all__ = ["Expert", "ExpertState", "GripperEnv", "get_default_config", "get_expert",
           "list_envs", "list_experts", "make_env"]
