"""Stage evaluation: the grid search on validation seeds, then each method's cell on test seeds.

The evaluator is one jitted function over (checkpoint, item); ``run_items`` feeds it equal chunks
of items sharded over the local devices; episode keys depend only on (seed, split, episode), so
every method and cell sees the same episodes (paired evaluation).

The grid of a method (``method_cells``): raw-weight gradient methods z x w_sr x w_fr, shift methods
z x shift (direction w_sr : w_fr = eval.sr_fr_ratio : 1), re-ranking z only; z over
``eval.z_choices`` (all of ``z_grid`` when empty), the Value-* methods one z-free guide. DP and
DP-SS run on the validation seeds too (``eval.baselines_on_val``), one "cell" each.
"""
from __future__ import annotations

import glob
import hashlib
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.guidance.controls import make_random_direction
from ppguide_jax.guidance.rerank import classifier_score
from ppguide_jax.guidance.steer import make_guidance, make_x0_guidance
from ppguide_jax.methods import Method, get_method
from ppguide_jax.pipeline.adapters import guide_config, log, value_guide_config
from ppguide_jax.pipeline.classifiers import guide_params_like
from ppguide_jax.pipeline.policy import load_policy_series
from ppguide_jax.rollout import even_batches, make_episode


def make_guidance_builder(cfg, policy: DiffusionPolicy) -> Callable:
  """``builder((guide_params (N_z, ...), z_idx, w_sr, w_fr)) -> guidance``, the paper's form (raw
  weights, repulsion -log P(FR)) with every z classifier evaluated and the item's one selected: the
  ``guidance_builder`` of ``rollout.make_episode`` / ``lanes.make_refill_evaluator`` for PPGuide."""
  apply_one = guide_config(cfg).model().apply
  c = policy.config

  def builder(args):
    guide_params, z_idx, w_sr, w_fr = args
    apply_z = lambda p, o, a, k: jax.vmap(apply_one, in_axes=(0, None, None, None))(p, o, a, k)[z_idx]
    return make_guidance(apply_z, guide_params, w_sr, w_fr, alphas_cumprod=policy.schedule.alphas_cumprod,
                         obs_shape=(c.obs_horizon, c.obs_dim), scale_by_sigma=cfg.eval.scale_by_sigma)

  return builder


def method_policy_args(cfg, policy: DiffusionPolicy, stochastic_steps: int, *, family: str = "gradient",
                       guide: str = "mil", num_candidates: int = 1, direction: str = "guide") -> dict:
  """The policy-call arguments of a method (``make_episode``'s and ``lanes.make_policy_refill``'s):
  stochastic_steps, guidance_builder, score_builder and num_candidates, whose builders take
  ``guide_args = (guide_params, z_idx, w_sr, w_fr, shift, rep_alt, net_params)`` of one item
  (see ``make_evaluator`` for the arguments). ``direction="random"`` replaces the gradient's
  direction by the random control of the same size (``guidance.controls``)."""
  if direction not in ("guide", "random"):
    raise ValueError(f"direction must be 'guide' or 'random', got {direction!r}")
  gc = guide_config(cfg) if guide == "mil" else value_guide_config(cfg)
  c = policy.config
  apply_one = gc.model().apply
  abar = policy.schedule.alphas_cumprod
  obs_shape = (c.obs_horizon, c.obs_dim)

  def select(guide_params, z_idx):
    return lambda p, o, a, k: jax.vmap(apply_one, in_axes=(0, None, None, None))(p, o, a, k)[z_idx]

  def builder(args):
    guide_params, z_idx, w_sr, w_fr, shift, rep_alt, net_params = args
    apply_z = select(guide_params, z_idx)
    if family == "rerank":
      return None
    if family == "x0":
      eps_fn = lambda x, k, cond: policy.eps(net_params, x, k, cond)
      g = make_x0_guidance(apply_z, guide_params, w_sr, w_fr, eps_fn=eps_fn, alphas_cumprod=abar,
                           obs_shape=obs_shape, repulsion=rep_alt, shift=shift)
    else:
      g = make_guidance(apply_z, guide_params, w_sr, w_fr, alphas_cumprod=abar, obs_shape=obs_shape,
                        scale_by_sigma=cfg.eval.scale_by_sigma, repulsion=rep_alt, shift=shift)
    return make_random_direction(g, control_key(cfg)) if direction == "random" else g

  def scorer(args):
    guide_params, z_idx = args[0], args[1]
    return classifier_score(select(guide_params, z_idx), guide_params, obs_shape)

  return dict(stochastic_steps=stochastic_steps, guidance_builder=builder,
              score_builder=scorer if family == "rerank" else None,
              num_candidates=num_candidates if family == "rerank" else 1)


def control_key(cfg) -> jax.Array:
  """The PRNG key of the random-direction controls' directions (its own stream of the seed)."""
  return jax.random.fold_in(jax.random.key(cfg.seed), 7)


def make_evaluator(cfg, env, policy: DiffusionPolicy, stochastic_steps: int, *, family: str = "gradient",
                   guide: str = "mil", num_candidates: int = 1, num_lanes: int = 0,
                   num_groups: int = 1, return_result: bool = False, direction: str = "guide") -> Callable:
  """A jitted ``fn(params (C,...), guide_params (G,...), keys (B, 2), z_idx (B,), w_sr (B,), w_fr (B,)
  [, shift (B,), rep_alt (B,)], mask (S,)[, num_valid=()]) -> success (C, B)``: one rollout per item
  and checkpoint.

  Every classifier of ``guide_params`` (the N_z MIL classifiers, or the one value guide) is
  evaluated and the item's one selected (all are tiny next to the U-Net), so classifier weights
  are never gathered per item. ``shift`` (> 0: strength in units of the x0 shift) and ``rep_alt``
  (True: repulsion log(1 - P(FR))) are per item and default to 0 / False (the paper's form).

  Args:
    family: "gradient", "x0" (x0 guidance through the denoiser) or "rerank" (best of
      ``num_candidates`` unguided samples by the classifier's log P(SR) - log P(FR)); DP and DP-SS
      run through "gradient" with the "none" mask.
    guide: "mil" (the z classifiers, ``guide_config``) or "value" (the action-value guide).
    direction: "guide" or "random" (the random-direction control of the same size).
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
  """
  policy_args = method_policy_args(cfg, policy, stochastic_steps, family=family, guide=guide,
                                   num_candidates=num_candidates, direction=direction)
  if num_lanes:
    return _refill_evaluator(env, policy, policy_args, num_lanes, num_groups, return_result)
  if return_result:
    raise ValueError("return_result needs lane refill (num_lanes > 0)")
  episode = make_episode(env, policy, horizon=env.episode_length, **policy_args)

  def one(params, guide_params, key_data, z_idx, w_sr, w_fr, shift, rep_alt, mask):
    key = jax.random.wrap_key_data(key_data)
    return episode(params, key, mask, (guide_params, z_idx, w_sr, w_fr, shift, rep_alt, params.net)).success

  items = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, 0, 0, None))
  jitted = jax.jit(jax.vmap(items, in_axes=(0, None, None, None, None, None, None, None, None)))

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, *rest, num_valid=None):
    del num_valid  # every item runs (padding included)
    return jitted(params, guide_params, keys, z_idx, w_sr, w_fr, *_full_form(w_sr, rest))

  fn.num_lanes = 0
  return fn


def _full_form(w_sr, rest: tuple) -> tuple:
  """(shift, rep_alt, mask) from the evaluator's trailing arguments, old (mask) or new form."""
  if len(rest) == 1:  # the paper's form: no shift, repulsion -log P(FR)
    return jnp.zeros(jnp.shape(w_sr), jnp.float32), jnp.zeros(jnp.shape(w_sr), bool), rest[0]
  return tuple(rest)


def _refill_evaluator(env, policy: DiffusionPolicy, policy_args: dict, num_lanes: int, num_groups: int,
                      return_result: bool) -> Callable:
  """``make_evaluator``'s fn with lane refill: ``lanes.make_refill_evaluator`` with the sweep's
  five per-item arguments (z_idx, w_sr, w_fr, shift, rep_alt) and the checkpoint's U-Net."""
  from ppguide_jax.lanes import make_refill_evaluator
  if num_groups < 1 or num_lanes % num_groups:
    raise ValueError(f"eval.lanes={num_lanes} must be a positive multiple of the {num_groups} lane groups (devices)")
  run = make_refill_evaluator(env, policy, horizon=env.episode_length, num_lanes=num_lanes, num_groups=num_groups,
                              num_item_args=5, with_net=True, return_result=return_result, **policy_args)

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, *rest, num_valid=None):
    n = jnp.shape(keys)[0] if num_valid is None else num_valid
    return run(params, guide_params, keys, z_idx, w_sr, w_fr, *_full_form(w_sr, rest), num_valid=jnp.int32(n))

  fn.num_lanes = num_lanes
  return fn


def _mesh_sharding():
  devices = jax.local_devices()
  mesh = jax.sharding.Mesh(np.asarray(devices), ("items",))
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("items")), len(devices)


def run_items(fn, params, guide_params, mask, keys, z_idx, w_sr, w_fr, chunk: int, desc: str,
              extra: tuple = (), batch: int | None = None, cache: str | None = None) -> np.ndarray:
  """Runs items in equal chunks of at most ``chunk`` (one compile), sharded over local devices.

  keys: (n, 2) uint32 raw episode keys; z_idx, w_sr, w_fr and each array of ``extra`` (further
  per-item arguments of ``fn``, after w_fr): (n,). Returns (C, n) bool.
  The n items are split into ceil(n / chunk) equal chunks (rounded up to a multiple of the
  device count), so 1200 items with chunk 1024 run as 2 x 600, not 2 x 1024 with 848 padded;
  a set smaller than ``chunk`` runs at its own size (one more compiled shape, cached by jit).
  With ``batch`` every chunk has exactly that size instead (one compiled shape shared by calls
  with different n, e.g. a method's validation and test items). The last chunk is padded with
  copies of the first item, whose results are dropped.
  With ``cache`` (a path prefix) each finished chunk is written to ``<cache>.<i>.npz`` (atomically,
  with a digest of its items' arguments) and a rerun takes a chunk from there when the digest
  matches, so an interrupted method resumes at its last finished chunk; ``clear_chunks`` removes
  the files once the method's result is written.
  """
  sharding, ndev = _mesh_sharding()
  n = keys.shape[0]
  if batch is None:
    chunk, n_pad = even_batches(n, chunk, ndev)
  else:
    chunk = -(-int(batch) // ndev) * ndev
    n_pad = -(-n // chunk) * chunk
  pad = lambda x: np.concatenate([x, np.repeat(x[:1], n_pad - n, axis=0)]) if n_pad > n else x
  arrays = [pad(np.asarray(x)) for x in (keys, z_idx, w_sr, w_fr) + tuple(extra)]
  from tqdm.auto import tqdm
  # Counts episodes (items x checkpoints), so the ETA is in the unit a person plans with; the
  # first chunk includes the compile.
  leaves = jax.tree.leaves(params)
  num_ckpt = int(leaves[0].shape[0]) if leaves and getattr(leaves[0], "ndim", 0) else None
  bar = tqdm(total=n * num_ckpt if num_ckpt else None, desc=desc, unit="episode", leave=False)
  outs = []
  for i, s in enumerate(range(0, n_pad, chunk)):
    host = [x[s:s + chunk] for x in arrays]
    path = f"{cache}.{i:03d}.npz" if cache else None
    digest = _chunk_digest(host, mask, min(chunk, n - s)) if cache else ""
    cached = _load_chunk(path, digest) if cache else None
    if cached is not None:
      outs.append(cached)
    else:
      start = time.time()
      args = [jax.device_put(x, sharding) for x in host]
      # A lane-refill evaluator never runs the padded items (num_valid); a fixed one runs them all.
      kw = {"num_valid": min(chunk, n - s)} if getattr(fn, "num_lanes", 0) else {}
      outs.append(np.asarray(fn(params, guide_params, *args, mask, **kw)))
      if cache:
        checkpoint.save_arrays(path, {"success": outs[-1], "digest": np.asarray(digest),
                                      "wall_s": np.float32(time.time() - start)})
    if bar.total is None:
      bar.total = n * outs[-1].shape[0]
    bar.update(max(0, min(chunk, n - s)) * outs[-1].shape[0])
  bar.close()
  return np.concatenate(outs, axis=1)[:, :n]


def _chunk_digest(host: list, mask, num_valid: int) -> str:
  """sha256 of a chunk's per-item arguments, the guided-step mask and the count of real items."""
  h = hashlib.sha256()
  for x in host + ([] if mask is None else [np.asarray(mask)]):
    x = np.ascontiguousarray(x)
    h.update(f"{x.dtype}{x.shape}".encode())
    h.update(x.tobytes())
  h.update(str(num_valid).encode())
  return h.hexdigest()


def _load_chunk(path: str, digest: str) -> np.ndarray | None:
  """A cached chunk's (C, chunk) success if the file exists, reads and has this digest, else None."""
  if not os.path.exists(path):
    return None
  try:
    r = checkpoint.load_arrays(path)
  except checkpoint.CheckpointError as e:
    log(f"[evaluation] ignoring unreadable chunk file: {e}")
    return None
  if str(r.get("digest", "")) != digest:
    log(f"[evaluation] ignoring {os.path.basename(path)}: written for other items")
    return None
  return r["success"]


def chunk_wall_s(cache: str) -> float:
  """Seconds the cached chunks of ``cache`` took when they ran (0 if none)."""
  total = 0.0
  for path in glob.glob(f"{glob.escape(cache)}.*.npz"):
    try:
      total += float(checkpoint.load_arrays(path).get("wall_s", 0.0))
    except checkpoint.CheckpointError:
      pass
  return total


def clear_chunks(cache: str) -> None:
  for path in glob.glob(f"{glob.escape(cache)}.*.npz"):
    os.remove(path)


def run_cell(fn, params, guide_params, mask, keys, z_i: int, w_sr: float, w_fr: float, chunk: int,
             desc: str, shift: float = 0.0, rep_alt: bool = False, batch: int | None = None,
             cache: str | None = None) -> np.ndarray:
  """One grid cell (z index, w_sr, w_fr[, shift, repulsion]) on every episode key, as the test split runs it.

  keys: (n, 2) uint32 raw episode keys. Returns (C, n) bool success.
  """
  n = keys.shape[0]
  full = lambda v, dt: np.full((n,), v, dt)
  return run_items(fn, params, guide_params, mask, keys, full(z_i, np.int32), full(w_sr, np.float32),
                   full(w_fr, np.float32), chunk, desc, extra=(full(shift, np.float32), full(rep_alt, bool)),
                   batch=batch, cache=cache)


def episode_keys(cfg, split: int, n: int) -> np.ndarray:
  """(n, 2) uint32 raw keys; episode i of a split gets the same key in every method and cell."""
  base = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), 5), split)
  return np.asarray(jax.random.key_data(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))))


def method_cells(cfg, method: Method) -> np.ndarray:
  """(G, 5) float32 grid cells of a method: (z index, z, w_sr, w_fr, shift); shift 0 = raw weights.

  DP and DP-SS: one cell of zeros. The Value-* methods: z index 0 and z NaN (one guide).
  """
  if not method.guided:
    return np.zeros((1, 5), np.float32)
  z_grid = [float(z) for z in cfg.z_grid]
  choices = tuple(cfg.eval.get("z_choices", ())) or tuple(z_grid)
  if method.guide == "value":
    zs = [(0, float("nan"))]
  else:
    zs = [(int(np.argmin(np.abs(np.asarray(z_grid) - z))), float(z)) for z in choices]
  if method.family == "rerank":
    pairs = [(0.0, 0.0, 0.0)]
  elif method.strength == "shift":
    ratio = float(cfg.eval.get("sr_fr_ratio", 0.1))
    pairs = [(ratio, 1.0, float(s)) for s in cfg.eval.get("shift_grid", (0.03, 0.1))]
  else:
    pairs = [(float(a), float(b), 0.0) for a in cfg.eval.w_sr_grid for b in cfg.eval.w_fr_grid]
  return np.asarray([(zi, z, a, b, s) for zi, z in zs for a, b, s in pairs], np.float32)


def evaluator_key(cfg, method: Method) -> tuple:
  """(stochastic steps, family, guide, candidates, direction): methods with the same key share one
  compiled evaluator."""
  n = int(cfg.eval.get("rerank_candidates", 1)) if method.family == "rerank" else 1
  family = "gradient" if method.family == "none" else method.family
  return (method.stochastic_steps(cfg.eval.ss_steps), family, method.guide, n, method.direction)


def call_shape(cfg, n_test: int, ndev: int) -> tuple[int, int]:
  """(items per compiled call, lanes per checkpoint and call) of the sweep's evaluation.

  Validation and test items of a method share the batch size of the n_test test items (one
  compile each); lanes are at most the call's items and a multiple of the devices (one lane pool
  per device).
  """
  batch, _ = even_batches(n_test, cfg.eval.chunk, ndev)
  return batch, min(-(-int(cfg.eval.get("lanes", 0)) // ndev) * ndev, batch)


def stage_evaluation(cfg, env, policy, policy_dir: str, classifiers_dir: str, out: str,
                     branches_dir: str | None = None, order: tuple[str, ...] = ()) -> dict:
  """Grid search on validation seeds, then the chosen cell of each method on fresh test seeds.

  The methods run in ``eval.methods`` order, those named in ``order`` first. Each method's
  episodes use the same seeds whatever runs before it (the pairing with DP), so the order changes
  no number.

  Writes ``<method>.npz`` per method (resumable): ``val`` (C, G, E_val) success over the grid
  cells (guided methods; DP and DP-SS with G = 1 when ``eval.baselines_on_val``), ``cell_values``
  (G, 4) (z, w_sr, w_fr, shift), ``best``, ``test`` (C, E_test) success, and the chosen cell.
  """
  epochs = tuple(cfg.eval.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  guides = {"mil": checkpoint.load_tree(os.path.join(classifiers_dir, "params.msgpack"), guide_params_like(cfg, policy))}
  if any(get_method(m).guide == "value" for m in cfg.eval.methods):
    from ppguide_jax.pipeline.branches import load_value_guide
    guides["value"] = load_value_guide(cfg, policy, branches_dir)
  n_val, n_test = cfg.eval.val_episodes, cfg.eval.test_episodes
  val_keys, test_keys = episode_keys(cfg, 0, n_val), episode_keys(cfg, 1, n_test)
  baselines_on_val = bool(cfg.eval.get("baselines_on_val", False))
  ndev = len(jax.local_devices())
  batch, lanes = call_shape(cfg, n_test, ndev)
  evaluators = {}
  summary, timing = {}, {}
  order = tuple(order)
  names = order + tuple(m for m in cfg.eval.methods if m not in order)
  for name in names:
    path = os.path.join(out, f"{name}.npz")
    if os.path.exists(path):
      log(f"[evaluation] {name}: cached")
      continue
    method = get_method(name)
    ek = evaluator_key(cfg, method)
    if ek not in evaluators:
      evaluators[ek] = make_evaluator(cfg, env, policy, ek[0], family=ek[1], guide=ek[2], num_candidates=ek[3],
                                      num_lanes=lanes, num_groups=ndev if lanes else 1, direction=ek[4])
    fn = evaluators[ek]
    guide_params = guides[method.guide]
    mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
    rep_alt = method.repulsion == "log_not_p"
    cells = method_cells(cfg, method)
    log(f"[evaluation] method {names.index(name) + 1}/{len(names)} {name}: "
        f"{_method_episodes(cfg, method)} episodes")
    # Each finished chunk of items is kept until the method's file is written, so a method cut
    # mid-way (a time limit, Ctrl-C) resumes at its last finished chunk; its wall time counts the
    # earlier runs' chunks.
    caches = [os.path.join(out, f"{name}.{phase}") for phase in ("val", "test")]
    earlier_s = sum(chunk_wall_s(c) for c in caches)
    start = time.time()
    result = {}
    if method.guided or baselines_on_val:
      g = cells.shape[0]
      keys = np.concatenate([val_keys] * g)  # item = cell * n_val + episode
      col = lambda j, dt: np.repeat(cells[:, j], n_val).astype(dt)
      val = run_items(fn, params, guide_params, mask, keys, col(0, np.int32), col(2, np.float32), col(3, np.float32),
                      cfg.eval.chunk, f"{name} val",
                      extra=(col(4, np.float32), np.full((g * n_val,), rep_alt, bool)),
                      batch=batch, cache=caches[0]).reshape(len(epochs), g, n_val)
      best = int(np.argmax(val.mean(axis=(0, 2))))  # first maximum: ties go to the earlier cell
      result.update(val=val, cell_values=cells[:, 1:], best=np.int32(best))
    else:
      best = 0
    zi, z, w_sr, w_fr, shift = (float(v) for v in cells[best])
    test = run_cell(fn, params, guide_params, mask, test_keys, int(zi), w_sr, w_fr, cfg.eval.chunk, f"{name} test",
                    shift=shift, rep_alt=rep_alt, batch=batch, cache=caches[1])
    n_items = test.size + (result["val"].size if "val" in result else 0)
    wall = earlier_s + time.time() - start
    guided, weighted = method.guided, method.guided and method.family != "rerank"
    result.update(test=test, z=np.float32(z if guided else np.nan), w_sr=np.float32(w_sr if weighted else np.nan),
                  w_fr=np.float32(w_fr if weighted else np.nan), shift=np.float32(shift if weighted and shift > 0 else np.nan),
                  wall_s=np.float32(wall), episodes=np.int64(n_items))
    checkpoint.save_arrays(path, result)
    for c in caches:
      clear_chunks(c)
    log(f"[evaluation] {name}: test success {test.mean():.3f} over {test.size} episodes "
        f"({n_items / wall:.1f} episodes/s incl. compile)")
  for name in cfg.eval.methods:
    r = checkpoint.load_arrays(os.path.join(out, f"{name}.npz"))
    summary[name] = float(r["test"].mean())
    timing[name] = float(r["wall_s"])
  return {"test_success": summary, "wall_s_by_method": timing}


def _method_episodes(cfg, method: Method) -> int:
  """Episodes a method runs: its validation cells (if any) and the test cell, on every eval checkpoint."""
  on_val = method.guided or bool(cfg.eval.get("baselines_on_val", False))
  cells = method_cells(cfg, method).shape[0] if on_val else 0
  return len(tuple(cfg.eval.epochs)) * (cells * cfg.eval.val_episodes + cfg.eval.test_episodes)


def about(cfg, env) -> str:
  n = sum(_method_episodes(cfg, get_method(m)) for m in cfg.eval.methods)
  return (f"{len(cfg.eval.methods)} methods on checkpoints {tuple(cfg.eval.epochs)}: {n} episodes x "
          f"{env.episode_length} steps (validation grid, then each method's chosen cell on "
          f"{cfg.eval.test_episodes} test seeds)")
