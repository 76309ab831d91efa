"""Lane refill for branch rollouts: a fixed pool of lanes runs every branch of a batch of states.

``branch.run_branches_at`` vmaps ``BranchFn.at_state`` over a batch of states: its S x N x R
branches run in one ``lax.while_loop`` that stops when the last of them is done, so a branch that
succeeded after three calls keeps its lane (sampler and physics) busy until the longest failure
of the batch has reached the horizon. Here, as ``rollout.lanes`` does for whole episodes, K lanes
run the E = S x N x R branches at the granularity of policy calls: every loop step each lane makes
one call of its branch (``BranchFn.lane_call``); a branch that is done (success, the env's done,
or L calls reached) writes its outcome and its lane loads the next pending branch, gathering the
state's recorded carry.

Each branch is computed as ``BranchFn.at_state`` computes it: the same candidates (one vmapped
``BranchFn.candidates`` over the states before the loop), the same continuation keys
(``fold_in(key_cont, r)``, call j's from ``fold_in(key_r, j)``) and the same call function, so its
outcome does not depend on its lane or when it started, as far as one element of a batched
computation does not depend on the batch around it (on XLA:CPU not always to the last bit; see
``rollout.lanes``). Branch b of state s is item (s * N + n) * R + r; items are handed out in that
order, each takes at most L loop steps, so ``lanes.step_budget(E, K, L)`` = ceil(E / K) * L steps
bound the loop.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from ppguide_jax.rollout.branch import BranchFn, BranchResult
from ppguide_jax.rollout.episode import StepCarry
from ppguide_jax.rollout.lanes import step_budget


@struct.dataclass
class _Lanes:
  """The K lanes between two loop steps; every field has a leading (K,) axis."""
  item: jax.Array  # (K,) int32, the branch in the lane; E when idle
  j: jax.Array  # (K,) int32, the call the lane makes next
  ctrl: Any  # the continuation's state
  carry: StepCarry


@struct.dataclass
class _Loop:
  lanes: _Lanes
  next_item: jax.Array  # () int32, the first branch not yet handed out
  step: jax.Array  # () int32, loop steps run
  success_step: jax.Array  # (E,) int32
  final_obs: jax.Array  # (E, obs_dim)


def _where(mask: jax.Array, new: Any, old: Any) -> Any:
  """Per-lane select of two pytrees with leading (K,) axes."""
  return jax.tree.map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def make_branch_refill(branch_fn: BranchFn, *, num_lanes: int) -> Callable:
  """Builds the lane-refill run of the branches of a batch of states.

  Args:
    branch_fn: from ``branch.make_branch_fn`` (its N, R, L and horizon).
    num_lanes: K, branches run in parallel (capped at S x N x R).

  Returns:
    ``run(params, carries, calls (S,) int32, keys (S,) typed keys) -> BranchResult`` with leading
    (S,) axes, equal to ``vmap(branch_fn.at_state)(params, carries, calls, keys)`` up to XLA's
    rounding in another program; ``carries`` is a StepCarry with leaves (S, ...). Pure and
    jittable; ``steps`` of the loop are not returned (``lanes.step_budget`` is the bound).
  """
  if not isinstance(num_lanes, int) or num_lanes < 1:
    raise ValueError(f"num_lanes must be a positive integer, got {num_lanes!r}")
  n, r, L = branch_fn.num_candidates, branch_fn.num_continuations, branch_fn.num_calls
  lane_call = jax.vmap(branch_fn.lane_call, in_axes=(None, 0, 0, 0, 0, 0, 0))

  def run(params, carries: StepCarry, calls: jax.Array, keys: jax.Array) -> BranchResult:
    s = calls.shape[0]
    e = s * n * r
    k = min(num_lanes, e)
    calls = jnp.asarray(calls, jnp.int32)
    cands, key_cont = jax.vmap(branch_fn.candidates, in_axes=(None, 0, 0))(params, carries, keys)
    obs, ctrl0, acts = jax.vmap(branch_fn.lane_init, in_axes=(None, 0, 0))(params, carries, cands)
    items = jnp.arange(e, dtype=jnp.int32)
    state_of, cand_of = items // (n * r), (items // r) % n
    key_items = jax.vmap(jax.random.fold_in)(key_cont[state_of], items % r)

    def fresh(item: jax.Array) -> _Lanes:
      """Lanes at the start of branch ``item`` (K,) (idle where item >= E)."""
      st = state_of[jnp.clip(item, 0, e - 1)]
      return _Lanes(item=jnp.minimum(item, e), j=calls[st], ctrl=jax.tree.map(lambda x: x[st], ctrl0),
                    carry=jax.tree.map(lambda x: x[st], carries))

    def body(loop: _Loop) -> _Loop:
      lanes = loop.lanes
      active = lanes.item < e
      row = jnp.clip(lanes.item, 0, e - 1)
      st = state_of[row]
      live = active & (lanes.j < L) & ~lanes.carry.done
      ctrl, carry = lane_call(params, lanes.ctrl, lanes.carry, lanes.j, calls[st], acts[st, cand_of[row]],
                              key_items[row])
      lanes = lanes.replace(ctrl=_where(live, ctrl, lanes.ctrl), carry=_where(live, carry, lanes.carry),
                            j=lanes.j + live.astype(jnp.int32))
      finished = active & ((lanes.j >= L) | lanes.carry.done)
      out = jnp.where(finished, row, e)  # out of range: dropped
      success_step = loop.success_step.at[out].set(lanes.carry.success_step, mode="drop")
      final_obs = loop.final_obs.at[out].set(lanes.carry.history[:, -1], mode="drop")
      # The finished lanes, in lane order, take the next pending branches.
      nxt = loop.next_item + jnp.cumsum(finished.astype(jnp.int32)) - 1
      lanes = _where(finished, fresh(jnp.where(finished, nxt, e)), lanes)
      return _Loop(lanes=lanes, next_item=jnp.minimum(loop.next_item + jnp.sum(finished.astype(jnp.int32)), e),
                   step=loop.step + 1, success_step=success_step, final_obs=final_obs)

    obs_dim = carries.history.shape[-1]
    loop0 = _Loop(lanes=fresh(jnp.arange(k, dtype=jnp.int32)), next_item=jnp.int32(k), step=jnp.int32(0),
                  success_step=jnp.zeros((e,), jnp.int32), final_obs=jnp.zeros((e, obs_dim), carries.history.dtype))
    budget = step_budget(e, k, L)
    loop = jax.lax.while_loop(lambda lp: (lp.step < budget) & jnp.any(lp.lanes.item < e), body, loop0)
    success_step = loop.success_step.reshape(s, n, r)
    return BranchResult(success=success_step <= branch_fn.horizon, success_step=success_step, cand_chunks=cands,
                        obs=obs, valid=~carries.done, final_obs=loop.final_obs.reshape(s, n, r, obs_dim))

  return run


@functools.lru_cache(maxsize=16)
def batched_refill(branch_fn: BranchFn, num_lanes: int) -> Callable:
  """The jitted refill run with ``branch._batched(branch_fn, "state")``'s arguments: (params, carries
  (B, ...), calls (B,), key data (B, 2) uint32) -> BranchResult (B, ...)."""
  run = make_branch_refill(branch_fn, num_lanes=num_lanes)
  return jax.jit(lambda params, carries, calls, key_data: run(params, carries, calls,
                                                              jax.random.wrap_key_data(key_data)))
