"""The evaluator: one jitted function over (checkpoint, item) that runs a method's episodes.

``policy_args`` builds the policy-call arguments of a method (the guidance and re-ranking
builders over one item's ``GuideItem``); ``make_evaluator`` vmaps ``rollout.make_episode`` over
the items and the checkpoints, or runs them with lane refill (``rollout.lanes``). Both take the
guide classifier's ``apply`` and the few settings they need, not a config: the pipeline's
``adapters.make_evaluator`` reads those from the config.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.guidance.controls import make_call_random_direction, make_random_direction
from ppguide_jax.guidance.rerank import classifier_score
from ppguide_jax.guidance.steer import make_guidance, make_x0_guidance
from ppguide_jax.rollout.episode import make_episode


DIRECTIONS = ("guide", "random", "random_call")


class GuideItem(NamedTuple):
  """The guidance arguments of one item (one episode of one grid cell).

  guide_params: the classifiers' parameters, leading axis N_z (the z classifiers) or 1 (a value
    guide); all are evaluated and ``z_idx`` selects the item's one.
  z_idx: () int32; w_sr, w_fr: () float32 raw weights (or the SR : FR direction with ``shift``);
  shift: () float32, > 0: strength in units of the x0 shift; rep_alt: () bool, repulsion
  log(1 - P(FR)) instead of -log P(FR); net_params: the checkpoint's U-Net (x0 guidance).
  """
  guide_params: Any
  z_idx: jax.Array
  w_sr: jax.Array
  w_fr: jax.Array
  shift: jax.Array
  rep_alt: jax.Array
  net_params: Any


def policy_args(policy: DiffusionPolicy, stochastic_steps: int, *, guide_apply: Callable, scale_by_sigma: bool,
                control_key: jax.Array, family: str = "gradient", num_candidates: int = 1,
                direction: str = "guide") -> dict:
  """The policy-call arguments of a method (``make_episode``'s and ``lanes.make_policy_refill``'s):
  stochastic_steps, guidance_builder, score_builder and num_candidates; the builders take one
  item's ``GuideItem`` (or the same fields as a tuple, as lane refill gathers them).

  Args:
    guide_apply: ``apply(params, obs, act, k) -> logits`` of one classifier.
    scale_by_sigma: the gradient guidance's sigma scaling (``guidance.steer.make_guidance``).
    control_key: the key of the random-direction control's directions.
    family: "gradient", "x0" or "rerank" (see ``make_evaluator``).
    direction: "guide", "random" (the gradient's direction replaced by a fresh random direction of
      the same size at every step) or "random_call" (one random direction held over each policy
      call's steps; ``guidance.controls``).
  """
  if direction not in DIRECTIONS:
    raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
  c = policy.config
  abar = policy.schedule.alphas_cumprod
  obs_shape = (c.obs_horizon, c.obs_dim)

  def select(guide_params, z_idx):
    return lambda p, o, a, k: jax.vmap(guide_apply, in_axes=(0, None, None, None))(p, o, a, k)[z_idx]

  def builder(args):
    item = GuideItem(*args)
    apply_z = select(item.guide_params, item.z_idx)
    if family == "rerank":
      return None
    if family == "x0":
      eps_fn = lambda x, k, cond: policy.eps(item.net_params, x, k, cond)
      g = make_x0_guidance(apply_z, item.guide_params, item.w_sr, item.w_fr, eps_fn=eps_fn, alphas_cumprod=abar,
                           obs_shape=obs_shape, repulsion=item.rep_alt, shift=item.shift)
    else:
      g = make_guidance(apply_z, item.guide_params, item.w_sr, item.w_fr, alphas_cumprod=abar, obs_shape=obs_shape,
                        scale_by_sigma=scale_by_sigma, repulsion=item.rep_alt, shift=item.shift)
    if direction == "random":
      return make_random_direction(g, control_key)
    return make_call_random_direction(g, control_key) if direction == "random_call" else g

  def scorer(args):
    guide_params, z_idx = args[0], args[1]
    return classifier_score(select(guide_params, z_idx), guide_params, obs_shape)

  return dict(stochastic_steps=stochastic_steps, guidance_builder=builder,
              score_builder=scorer if family == "rerank" else None,
              num_candidates=num_candidates if family == "rerank" else 1)


def make_evaluator(env, policy: DiffusionPolicy, stochastic_steps: int, *, guide_apply: Callable,
                   scale_by_sigma: bool, control_key: jax.Array, family: str = "gradient", num_candidates: int = 1,
                   num_lanes: int = 0, num_groups: int = 1, return_result: bool = False,
                   direction: str = "guide", outcomes: bool = False, measure_shift: bool = False) -> Callable:
  """A jitted ``fn(params (C,...), guide_params (G,...), keys (B, 2), z_idx (B,), w_sr (B,), w_fr (B,)
  [, shift (B,), rep_alt (B,)], mask (S,)[, num_valid=()]) -> success (C, B)``: one rollout per item
  and checkpoint (with ``outcomes``, a dict of them: ``episode_outcomes``).

  Every classifier of ``guide_params`` (the N_z MIL classifiers, or the one value guide) is
  evaluated and the item's one selected (all are tiny next to the U-Net), so classifier weights
  are never gathered per item. ``shift`` and ``rep_alt`` (see ``GuideItem``) are per item and
  default to 0 / False (the paper's form).

  Args:
    guide_apply, scale_by_sigma, control_key, direction: see ``policy_args``.
    family: "gradient", "x0" (x0 guidance through the denoiser) or "rerank" (best of
      ``num_candidates`` unguided samples by the classifier's log P(SR) - log P(FR)); DP and DP-SS
      run through "gradient" with the "none" mask.
    num_lanes: 0: every item has its own lane for the whole horizon (``make_episode`` vmapped).
      K > 0: lane refill (``lanes.make_refill``): K lanes per checkpoint run the B items, a lane
      whose episode ended taking the next one; item i's outcome is that of its own episode,
      whichever lane ran it. Items from ``num_valid`` on (the padding of a fixed-shape call) are
      then never run. ``fn.num_lanes`` tells which.
    num_groups: with lanes, independent lane pools over consecutive equal slices of the B items
      (one per device when the items are sharded, so no lane reads another device's items);
      must divide K and B.
    return_result: with lanes, return the whole ``lanes.RefillResult`` (leaves (C, B); calls,
      lanes and loop steps for a benchmark's utilisation) instead of the success array.
    outcomes: without lanes, return ``episode_outcomes``' dict (success, route, first chunk and,
      with ``measure_shift``, the chunk shift at every call) instead of the success array.
  """
  args = policy_args(policy, stochastic_steps, guide_apply=guide_apply, scale_by_sigma=scale_by_sigma,
                     control_key=control_key, family=family, num_candidates=num_candidates, direction=direction)
  if num_lanes:
    return _refill_evaluator(env, policy, args, num_lanes, num_groups, return_result)
  if return_result:
    raise ValueError("return_result needs lane refill (num_lanes > 0)")
  if measure_shift and not outcomes:
    raise ValueError("measure_shift needs outcomes=True (the shift is an outcome, not success)")
  episode = make_episode(env, policy, horizon=env.episode_length, measure_shift=measure_shift, **args)
  read = episode_outcomes if outcomes else (lambda r: r.success)

  def one(params, guide_params, key_data, z_idx, w_sr, w_fr, shift, rep_alt, mask):
    key = jax.random.wrap_key_data(key_data)
    return read(episode(params, key, mask, GuideItem(guide_params, z_idx, w_sr, w_fr, shift, rep_alt, params.net)))

  items = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, 0, 0, None))
  jitted = jax.jit(jax.vmap(items, in_axes=(0, None, None, None, None, None, None, None, None)))

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, *rest, num_valid=None):
    del num_valid  # every item runs (padding included)
    return jitted(params, guide_params, keys, z_idx, w_sr, w_fr, *_full_form(w_sr, rest))

  fn.num_lanes, fn.outcomes = 0, outcomes
  return fn


def episode_outcomes(result) -> dict:
  """What an outcome evaluator keeps of a ``RolloutResult`` (one episode; leading axes added by vmap):
  "success" () bool; "first_chunk" (T_p, A): the first call's sampled chunk (normalised); "route" ()
  float32 where the env reports ``metrics['route']`` (the fork's decision); with ``measure_shift``
  "call_shift" (L,) float32 and "call_valid" (L,) bool (the executed calls)."""
  out = {"success": result.success, "first_chunk": result.bags.act_chunks[0]}
  if isinstance(result.metrics, dict) and "route" in result.metrics:
    out["route"] = result.metrics["route"]
  if result.call_shift is not None:
    out.update(call_shift=result.call_shift, call_valid=result.bags.mask)
  return out


def _full_form(w_sr, rest: tuple) -> tuple:
  """(shift, rep_alt, mask) from the evaluator's trailing arguments, old (mask) or new form."""
  if len(rest) == 1:  # the paper's form: no shift, repulsion -log P(FR)
    return jnp.zeros(jnp.shape(w_sr), jnp.float32), jnp.zeros(jnp.shape(w_sr), bool), rest[0]
  return tuple(rest)


def _refill_evaluator(env, policy: DiffusionPolicy, args: dict, num_lanes: int, num_groups: int,
                      return_result: bool) -> Callable:
  """``make_evaluator``'s fn with lane refill: ``lanes.make_refill_evaluator`` with the sweep's
  five per-item arguments (z_idx, w_sr, w_fr, shift, rep_alt) and the checkpoint's U-Net."""
  from ppguide_jax.rollout.lanes import make_refill_evaluator
  if num_groups < 1 or num_lanes % num_groups:
    raise ValueError(f"eval.lanes={num_lanes} must be a positive multiple of the {num_groups} lane groups (devices)")
  run = make_refill_evaluator(env, policy, horizon=env.episode_length, num_lanes=num_lanes, num_groups=num_groups,
                              num_item_args=5, with_net=True, return_result=return_result, **args)

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, *rest, num_valid=None):
    n = jnp.shape(keys)[0] if num_valid is None else num_valid
    return run(params, guide_params, keys, z_idx, w_sr, w_fr, *_full_form(w_sr, rest), num_valid=jnp.int32(n))

  fn.num_lanes = num_lanes
  return fn
