"""Closed-loop rollouts: one episode (`episode`), lane refill (`lanes`), counterfactual branches
from exact simulator states (`branch`) and batch sizes (`batching`). Episodes record their
trajectories as MIL bags (``mil.bags.Bags``). Depends on diffusion/, guidance/ and mil/; data/
imports from here, never the reverse."""
from ppguide_jax.rollout.batching import even_batches
from ppguide_jax.rollout.episode import (GuidanceBuilder, RolloutResult, StepCarry, check_env_policy, execute_actions,
                                         initial_carry, jit_rollout, make_env_step, make_episode, make_policy_call,
                                         num_calls, rollout)

__all__ = ["GuidanceBuilder", "RolloutResult", "StepCarry", "check_env_policy", "even_batches",
           "execute_actions", "initial_carry", "jit_rollout", "make_env_step", "make_episode",
           "make_policy_call", "num_calls", "rollout"]
