"""Experiment configuration: the default config, its presets and its validation.

``default_config(task)`` is the paper's protocol, assembled from one function per section
(``_demos()``, ``_policy()``, ...: each field's comment sits beside it). A preset is a small
function that takes that config and overrides a few fields; ``PRESET_TABLE`` maps its name to it
and ``base_config(task, preset)`` applies one. A task's ``configs/<task>.py`` calls ``base_config``
and may override a few fields more. Presets:
  "full"   (default) the paper's protocol, powered: reference network, 100 DDPM steps, rollouts
           of epochs 250..450, evaluation at 500 and 550 on a small grid, 250 validation episodes
           per cell and 1000 test episodes per method and checkpoint.
  "hetero" as full, evaluated on much later checkpoints (1300..1600), the guide still trained
           on rollouts of 250..450 (the paper's heterogeneous setting).
  "smoke"  CPU, the whole pipeline in minutes: tiny networks, few episodes.
  "ci"     smaller still, for the end-to-end test.
"""
from __future__ import annotations

import difflib
import os
from typing import Any, Callable

import ml_collections

from ppguide_jax.evaluate.methods import METHODS, PAPER_METHODS

ConfigDict = ml_collections.ConfigDict


def did_you_mean(name: str, choices) -> str:
  """' (did you mean X?)' for the closest of ``choices`` to a misspelt ``name``, else ''."""
  close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
  return f" (did you mean {close[0]!r}?)" if close else ""


# ----------------------------------------------------------------------------------------------
# The default config ("full"), one function per section.


def _env() -> ConfigDict:
  """Overrides of the task's default_config() (e.g. episode_length); none by default."""
  return ConfigDict()


def _demos() -> ConfigDict:
  """Expert demonstrations; the base policy trains on `fraction` of the successful ones."""
  d = ConfigDict()
  d.num_episodes = 200
  d.noise_std = 0.1
  d.fraction = 0.1
  # Episodes per compiled expert rollout (0 = all at once). The CPU presets use 50: jaxlib 0.10's
  # batched CPU Cholesky (MJX's Newton solver) was seen to deadlock at 100+ parallel episodes.
  d.batch_size = 0
  # A low-dim robomimic-format file to train on instead of the scripted expert's demos (""):
  # its obs keys in order (empty: the order the file stores) and an optional mask/ split.
  d.hdf5_path = ""
  d.hdf5_obs_keys = ()
  d.hdf5_filter_key = ""
  return d


def _policy() -> ConfigDict:
  """Base diffusion policy (Diffusion Policy's low-dim CNN defaults)."""
  p = ConfigDict()
  p.obs_horizon = 2
  p.pred_horizon = 16
  p.action_horizon = 8
  p.down_dims = (256, 512, 1024)
  p.diffusion_step_embed_dim = 256
  p.kernel_size = 5
  p.n_groups = 8
  p.num_train_steps = 100
  p.schedule = "squaredcos_cap_v2"
  p.sampler = "ddpm"
  p.num_inference_steps = ml_collections.config_dict.placeholder(int)
  p.conv_impl = "im2col"
  # Computation dtype of the U-Net when sampling (rollouts, evaluation): "float32" or "bfloat16"
  # (bf16 matmuls and activations; GroupNorm statistics, sampler update and eps in float32).
  # Training is float32 either way, so this field does not re-train the policy.
  p.inference_dtype = "float32"
  return p


def _train() -> ConfigDict:
  """Training of the base policy: its epochs, the saved checkpoints and the optimiser."""
  t = ConfigDict()
  t.num_epochs = 550
  t.checkpoint_epochs = (250, 300, 350, 400, 450, 500, 550)
  t.batch_size = 256
  t.learning_rate = 1e-4
  t.weight_decay = 1e-6
  t.warmup_steps = 500
  t.resume_every = 50
  return t


def _rollouts() -> ConfigDict:
  """Rollouts of early checkpoints: the MIL's training bags."""
  r = ConfigDict()
  r.epochs = (250, 300, 350, 400, 450)
  r.episodes_per_checkpoint = 100
  return r


def _mil() -> ConfigDict:
  """Gated-attention MIL (the z-score relabelling grid is the top-level ``z_grid``)."""
  m = ConfigDict()
  m.encoder_dims = (256,)
  m.attention_dim = 128
  m.num_steps = 2000
  m.learning_rate = 1e-3
  m.weight_decay = 1e-4  # coupled L2, as the reference's torch Adam(weight_decay=1e-4)
  # Share of the bags held out of MIL training (a seeded random split) to measure how well its
  # success prediction generalises: train accuracy 1.0 next to a held-out one near the majority
  # share means the MIL memorised its bags and its attention is not to be trusted. Held-out bags
  # still get attention and labels. 0 trains on every bag and measures nothing.
  m.val_fraction = 0.2
  # Which parameters label the instances: "last" (after num_steps updates, the paper's fixed
  # schedule) or "best_val" (those of the step with the lowest held-out BCE: early stopping,
  # needs val_fraction > 0). The stage summary gives the held-out curve's minimum either way.
  m.select = "last"
  # Mask the first calls of every bag out of the MIL, relabelling and classifier training
  # (0 = the paper's bags; see pipeline.load_bags for why 1 is worth trying).
  m.skip_calls = 0
  return m


def _classifier() -> ConfigDict:
  """Guide classifiers, one per z threshold, trained in one vmapped call."""
  g = ConfigDict()
  g.hidden_dims = (256, 256)
  g.num_steps = 3000
  g.batch_size = 512
  g.learning_rate = 1e-3
  g.imbalance = "weighted"
  g.noise_actions = True  # train on noised chunks x_k at random diffusion steps
  # "paper": PPGuide's classifier (clean chunks, no step input, plain cross-entropy: imbalance and
  # noise_actions are then ignored); "noise_aware": noised chunks with k as input, `imbalance` as
  # set (this library's earlier default; a config without the field means it).
  g.mode = "paper"
  return g


def _branches() -> ConfigDict:
  """Counterfactual branch rollouts (ppguide_jax/rollout/branch.py, stage `branches`).

  The stage runs after `classifiers`: from `num_states` states along the episodes of checkpoint
  `epoch` (any saved checkpoint: the rollouts stage's episodes when it is one of `rollouts.epochs`,
  else the stage's own rollout of it on fresh seeds; either way each branch starts from its
  episode's recorded state), at relative positions `positions` of the episodes (or at the call
  indices `calls`), `num_candidates` policy chunks
  each, executed and continued with the unguided policy under `num_continuations` seeds. Gives
  the ground truth of whether the action matters and whether the guide ranks actions, and trains
  the action-value guide of the Value-* methods.
  """
  b = ConfigDict()
  b.enabled = True
  b.epoch = 450  # default_config sets the first evaluation checkpoint
  b.num_states = 200
  b.num_candidates = 8
  b.num_continuations = 4
  b.positions = (0.1, 0.3, 0.5, 0.7, 0.9)
  b.calls = ()  # absolute call indices (decision states); when set, used instead of positions
  b.chunk = 64  # states per compiled call (each state runs num_candidates x num_continuations lanes)
  b.value_steps = 2000  # Adam steps of the action-value guide
  b.value_hidden_dims = (256, 256)
  b.value_select = "held_out"  # Adam steps chosen on the out-of-fold loss ("last": all value_steps)
  return b


def _eval() -> ConfigDict:
  """Evaluation grid: methods x checkpoints x z x w_sr x w_fr x episodes.

  The powered protocol: a small grid at 250 validation episodes per cell and checkpoint, and 1000
  paired test episodes per method and checkpoint (minimum detectable paired difference about 5
  points at 80% power if a third of the pairs are discordant; the report prints it).
  """
  e = ConfigDict()
  e.epochs = (500, 550)
  # In the order a partial run should measure them: the baseline, the paper's method, then the
  # variants most likely to steer (a stronger shift, the action-value guide), then the rest.
  e.methods = ("DP", "PPGuide", "PPGuide-shift", "Value-rerank", "Rerank", "Value-shift", "PPGuide-CG",
               "PPGuide-x0", "DP-SS", "PPGuide-SS")
  e.w_sr_grid = (0.03,)
  e.w_fr_grid = (0.25, 0.35)
  e.scale_by_sigma = False  # eq. 5's magnitudes (see guidance/steer.py)
  e.ss_steps = 4
  e.val_episodes = 250  # per grid cell and checkpoint, to choose the cell
  e.test_episodes = 1000  # fresh seeds, to report the chosen cell
  # At most this many rollout items (cell x episode) per compiled call and checkpoint, split
  # evenly. 1000 items x 2 checkpoints per call on 512 lanes per checkpoint: the test split in one
  # call (its 1000 episodes refill 512 lanes), a validation grid (250 or 500 items) in one call of
  # the same shape (with lane refill its padding is never run): one compile per evaluator.
  e.chunk = 1000
  # The guided methods' grid uses these z of z_grid (empty: all of them).
  e.z_choices = (2.0,)
  # "shift" methods (methods.py): the RMS change of the predicted clean chunk per guided step,
  # with the direction's mix w_sr : w_fr = sr_fr_ratio : 1.
  e.shift_grid = (0.03, 0.1)
  e.sr_fr_ratio = 0.1
  e.rerank_candidates = 4  # N of the Rerank methods (each call samples N chunks: N times DP's cost)
  # Lane refill (ppguide_jax/rollout/lanes.py): each compiled call runs its `chunk` items per
  # checkpoint on `lanes` lanes, a lane whose episode ended (success or horizon) taking the next
  # item, so finished episodes stop costing physics and sampling; an item's outcome is its own
  # episode's, whichever lane ran it. 0: every item holds its own lane for the whole horizon (the
  # fixed batch).
  e.lanes = 512
  # DP and DP-SS also run on the validation seeds, so validation curves compare like with like.
  e.baselines_on_val = True
  return e


def _videos() -> ConfigDict:
  """Videos (stage `videos`, after `evaluation`); off on the CPU presets.

  Per method of `methods`, the first `per_outcome` successful and failed test episodes on the
  first evaluation checkpoint, re-run and rendered with MuJoCo's renderer (EGL, else OSMesa, or
  MUJOCO_GL's backend) into the report; without a GL backend the report says why none was
  rendered.
  """
  v = ConfigDict()
  v.enabled = True
  v.methods = ("DP", "PPGuide")  # one compiled episode serves both
  v.per_outcome = 1
  v.fps = 20.0
  v.stride = 2  # every 2nd env step (played at fps / stride)
  v.width = 320
  v.height = 240
  return v


# Decision states of the branches stage at the GPU presets: call indices during the expert's task.
# square: its expert's whole task is 72 steps (9 calls of T_a = 8); states picked by relative
# position put half of a failed bag's states after it, where nothing is left to decide.
_DECISION_CALLS = {"square": (0, 2, 4, 6, 8), "square_bimodal": (0, 2, 4, 6, 8)}


def default_config(task: str) -> ConfigDict:
  """Returns a fresh config for ``task`` at the default preset, "full" (the module docstring)."""
  c = ConfigDict()
  c.task = task
  c.preset = "full"
  c.seed = 0
  # Deterministic XLA:GPU kernels (ppguide_jax/runtime.py): same config and seed, same numbers on
  # the GPU too. Set False to trade that for the speed of XLA's default GPU kernels.
  c.deterministic = True
  c.env = _env()
  c.demos = _demos()
  c.policy = _policy()
  c.train = _train()
  c.rollouts = _rollouts()
  c.mil = _mil()
  # The MIL's z-score relabelling grid: one guide classifier per threshold.
  c.z_grid = (1.5, 1.75, 2.0, 2.25)
  c.classifier = _classifier()
  c.eval = _eval()
  c.branches = _branches()
  c.branches.calls = _DECISION_CALLS.get(task, ())
  # The first evaluation checkpoint's own decisions (not a rollouts checkpoint: the branches stage
  # rolls its episodes out itself, on fresh seeds), and the action-value guide from them.
  c.branches.epoch = c.eval.epochs[0]
  c.videos = _videos()
  return c


# ----------------------------------------------------------------------------------------------
# Presets: each takes the default config and overrides a few fields.


# Episode horizons of the CPU presets: square's are cut to what its expert (at most 76 steps) and
# a weak policy need; every other task keeps its default horizon, which its longer expert needs
# (transport ~270 steps, kitchen ~265, coffee_prep ~225: a 200-step cut would leave no demos).
_CPU_HORIZONS = {"square": {"smoke": 120, "ci": 100}, "square_bimodal": {"smoke": 120, "ci": 100}}


def _full(c: ConfigDict) -> ConfigDict:
  """The default config as it is: the paper's protocol, powered."""
  return c


def _hetero(c: ConfigDict) -> ConfigDict:
  """As full, evaluated on much later checkpoints; the guide still trains on epochs 250..450."""
  c.train.num_epochs = 1600
  c.train.checkpoint_epochs = (250, 300, 350, 400, 450, 1300, 1400, 1500, 1600)
  c.eval.epochs = (1300, 1400, 1500, 1600)
  c.branches.epoch = c.eval.epochs[0]
  return c


def _cpu(c: ConfigDict, preset: str) -> ConfigDict:
  """What the CPU presets share: small batches and networks, no lane refill, no videos."""
  c.demos.batch_size = 50
  c.train.learning_rate = 1e-3
  c.mil.encoder_dims, c.mil.attention_dim = (64,), 32
  c.classifier.hidden_dims = (64, 64)
  c.classifier.batch_size = 256
  # The paper's five methods on every z of z_grid (smoke takes a subset of the methods).
  c.eval.methods = PAPER_METHODS
  c.eval.z_choices = ()
  # No lane refill on the CPU presets: each compiled call holds all its items at once (nothing to
  # refill), and the refill loop's compile cost 40 s more than the fixed batch's on 2 cores.
  c.eval.lanes = 0
  c.videos.enabled = False
  c.branches.calls = ()  # the CPU presets branch at relative positions of their short episodes
  if c.task in _CPU_HORIZONS:
    c.env.episode_length = _CPU_HORIZONS[c.task][preset]
  return c


def _smoke(c: ConfigDict) -> ConfigDict:
  """CPU, the whole pipeline in minutes: tiny networks, few episodes."""
  c = _cpu(c, "smoke")
  c.demos.num_episodes = 100
  c.policy.down_dims = (32, 64, 128)
  c.policy.diffusion_step_embed_dim = 32
  c.policy.num_train_steps = 20
  # Measured on 2 CPU cores: batch 64 x 11 steps/epoch reaches 19-25% success by epoch 100-200
  # with this tiny network (batch 256 x 3 steps/epoch for 150 epochs stayed at 0%).
  c.train.batch_size = 64
  c.train.num_epochs = 200
  c.train.checkpoint_epochs = (100, 125, 150, 175, 200)
  c.train.warmup_steps = 50
  c.rollouts.epochs = (100, 125, 150)
  c.rollouts.episodes_per_checkpoint = 24
  c.mil.num_steps = 500
  c.classifier.num_steps = 500
  c.branches.enabled = False  # the CPU smoke run stays short; the ci preset covers the stage
  c.z_grid = (1.5, 2.0)
  c.eval.epochs = (175, 200)
  c.eval.w_sr_grid = (0.03,)
  c.eval.w_fr_grid = (0.25, 0.35)
  c.eval.val_episodes = 8
  c.eval.test_episodes = 16
  c.eval.chunk = 16  # divides every item count above: one compiled shape, no padded work
  # A stated subset of the paper's five methods, in one compiled evaluator: the stochastic-
  # sampling pair (DP-SS, PPGuide-SS) needs a second compile and 4x the sampling, which cost
  # 3 of the 10 minutes of a 2-core first run (2026-12-15); the ci and full presets run them.
  c.eval.methods = ("DP", "PPGuide-CG", "PPGuide")
  return c


def _ci(c: ConfigDict) -> ConfigDict:
  """Smaller still than smoke, for the end-to-end test: every stage, a few episodes each."""
  c = _cpu(c, "ci")
  c.demos.num_episodes = 8
  c.demos.fraction = 0.5
  c.policy.down_dims = (16, 32)
  c.policy.diffusion_step_embed_dim = 16
  c.policy.num_train_steps = 10
  c.train.num_epochs = 6
  c.train.checkpoint_epochs = (2, 4, 6)
  c.train.warmup_steps = 5
  c.train.resume_every = 2
  c.rollouts.epochs = (2, 4)
  c.rollouts.episodes_per_checkpoint = 4
  c.mil.num_steps = 50
  c.classifier.num_steps = 50
  c.branches.epoch = 4
  c.branches.num_states = 4
  c.branches.num_candidates = 2
  c.branches.num_continuations = 2
  c.branches.positions = (0.2, 0.6)
  c.branches.chunk = 4
  c.branches.value_steps = 20
  c.branches.value_hidden_dims = (32, 32)
  c.z_grid = (1.0, 1.5)
  c.eval.epochs = (4, 6)
  c.eval.w_sr_grid = (0.03,)
  c.eval.w_fr_grid = (0.3,)
  c.eval.val_episodes = 2
  c.eval.test_episodes = 4
  c.eval.chunk = 4
  return c


PRESET_TABLE: dict[str, Callable[[ConfigDict], ConfigDict]] = {
    "full": _full,
    "hetero": _hetero,
    "smoke": _smoke,
    "ci": _ci,
}
PRESETS = tuple(PRESET_TABLE)


def base_config(task: str, preset: str = "full") -> ConfigDict:
  """Returns a fresh config for ``task`` at ``preset`` (see the module docstring)."""
  if preset not in PRESET_TABLE:
    raise ValueError(f"unknown preset {preset!r}{did_you_mean(preset, PRESETS)}; expected one of {PRESETS}")
  c = PRESET_TABLE[preset](default_config(task))
  c.preset = preset
  return c


# ----------------------------------------------------------------------------------------------
# Reading a config.json back, and migrating one written before a field existed.

# Fields added after work directories were written, with the value that means "as before" (not
# always today's default: branches.value_select was "last" before "held_out" existed). A
# config.json without one gets that value when it is read (``config_from_dict``), and at that value
# a field is left out of every stage's fingerprint (``pipeline.workdir``), so older work directories
# keep theirs. The eval fields that only the methods added with them read are neutral at their
# defaults.
AS_BEFORE: dict[str, Any] = {
    "policy.inference_dtype": "float32",
    "classifier.mode": "noise_aware",
    "eval.z_choices": (),
    "eval.shift_grid": (0.03, 0.1),
    "eval.sr_fr_ratio": 0.1,
    "eval.rerank_candidates": 4,
    "eval.baselines_on_val": False,
    "eval.lanes": 0,
    "demos.hdf5_path": "",
    "demos.hdf5_obs_keys": (),
    "demos.hdf5_filter_key": "",
    "branches.calls": (),
    "branches.value_select": "last",
}
# Optional sections added later: a config.json without one had the stage off.
_ADDED_SECTIONS: dict[str, Callable[[], ConfigDict]] = {"branches": _branches, "videos": _videos}


def migrate(c: ConfigDict) -> ConfigDict:
  """Fills in, in place, what a config written before a field or section existed lacks: the
  fields of ``AS_BEFORE`` at their "as before" value, the later optional sections switched off.
  A config that has them all is unchanged; so are its stage fingerprints (returns ``c``)."""
  added = [name for name in _ADDED_SECTIONS if name not in c]
  for name in added:
    c[name] = _ADDED_SECTIONS[name]()
    c[name].enabled = False
  for path, value in AS_BEFORE.items():
    section, field = path.split(".")
    if field not in c[section] or section in added:
      c[section][field] = value
  return c


def config_from_dict(d: dict) -> ConfigDict:
  """The inverse of the pipeline's ``config.json``: nested dicts -> ConfigDict, lists -> tuples,
  migrated (``migrate``) when the file predates a field.

  ``pipeline.fingerprints`` of the result equal those of the config that wrote the JSON.
  """
  def conv(v):
    if isinstance(v, dict):
      return ConfigDict({k: conv(x) for k, x in v.items()})
    if isinstance(v, list):
      return tuple(conv(x) for x in v)
    return v
  return migrate(conv(d))


# ----------------------------------------------------------------------------------------------
# Validation: one check per concern, run in this order (the first failure is the one reported).
# A config.json written before a field existed is migrated when read (``config_from_dict``).


def _fail(field: str, msg: str):
  raise ValueError(f"config.{field}: {msg}")


def _at_least_one(fields: dict) -> None:
  for field, value in fields.items():
    if int(value) < 1:
      _fail(field, f"must be >= 1, got {value}")


def _check_task(c: ConfigDict) -> None:
  from ppguide_jax.envs import list_envs  # pylint: disable=import-outside-toplevel
  if c.task not in list_envs():
    _fail("task", f"unknown task {c.task!r}{did_you_mean(c.task, list_envs())}; registered: {list_envs()}")


def _check_guidance(c: ConfigDict) -> None:
  """The methods are given; the guide's mode, z choices and shift grid are well formed."""
  if not c.eval.methods:
    _fail("eval.methods", "empty")
  if c.classifier.mode not in ("paper", "noise_aware"):
    _fail("classifier.mode", f"must be 'paper' or 'noise_aware', got {c.classifier.mode!r}")
  for z in c.eval.z_choices:
    if not any(abs(z - g) < 1e-9 for g in c.z_grid):
      _fail("eval.z_choices", f"{z} is not in z_grid {tuple(c.z_grid)}")
  if any(not s > 0 for s in c.eval.shift_grid):
    _fail("eval.shift_grid", f"shifts must be > 0, got {tuple(c.eval.shift_grid)}")
  if not c.eval.sr_fr_ratio >= 0:
    _fail("eval.sr_fr_ratio", f"must be >= 0, got {c.eval.sr_fr_ratio}")


def _check_videos(c: ConfigDict) -> None:
  vid = c.videos
  if not vid.enabled:
    return
  for m in vid.methods:
    if m not in tuple(c.eval.methods):
      _fail("videos.methods", f"{m!r} is not one of eval.methods {tuple(c.eval.methods)}")
  _at_least_one({f"videos.{name}": vid[name] for name in ("per_outcome", "stride", "width", "height")})
  if not vid.fps > 0:
    _fail("videos.fps", f"must be > 0, got {vid.fps}")


def _check_evaluator(c: ConfigDict) -> None:
  """Lane refill and the Rerank methods' candidates."""
  if int(c.eval.lanes) < 0:
    _fail("eval.lanes", f"must be >= 0 (0 = no lane refill), got {c.eval.lanes}")
  if int(c.eval.rerank_candidates) < 1:
    _fail("eval.rerank_candidates", f"must be >= 1, got {c.eval.rerank_candidates}")


def _check_branches(c: ConfigDict) -> None:
  """On when a Value-* method needs it; when on, its sizes, checkpoint and positions."""
  uses_value = any(METHODS[m].guide == "value" for m in c.eval.methods if m in METHODS)
  b = c.branches
  enabled = bool(b.enabled)
  if uses_value and not enabled:
    _fail("branches.enabled", "the Value-* methods need the branches stage (its action-value guide)")
  if not enabled:
    return
  _at_least_one({f"branches.{name}": b[name]
                 for name in ("num_states", "num_candidates", "num_continuations", "chunk", "value_steps")})
  if b.epoch not in tuple(c.train.checkpoint_epochs):
    _fail("branches.epoch", f"{b.epoch} is not a saved policy checkpoint (train.checkpoint_epochs "
          f"{tuple(c.train.checkpoint_epochs)})")
  if any(int(q) != q or q < 0 for q in b.calls):
    _fail("branches.calls", f"call indices must be integers >= 0, got {tuple(b.calls)}")
  if b.value_select not in ("held_out", "last"):
    _fail("branches.value_select", f"must be 'held_out' or 'last', got {b.value_select!r}")
  if not b.positions or any(not 0.0 <= q < 1.0 for q in b.positions):
    _fail("branches.positions", f"relative call positions must lie in [0, 1), got {tuple(b.positions)}")


def _check_grid(c: ConfigDict) -> None:
  """Known methods; non-empty grids; weights >= 0 and z thresholds in (0, 5)."""
  for m in c.eval.methods:
    if m not in METHODS:
      _fail("eval.methods", f"unknown method {m!r}; expected some of {list(METHODS)}")
    src = METHODS[m].cell_of
    if src and src not in tuple(c.eval.methods):
      _fail("eval.methods", f"{m!r} runs at the cell {src!r} chose, so {src!r} must be in eval.methods too")
  grids = {"eval.w_sr_grid": c.eval.w_sr_grid, "eval.w_fr_grid": c.eval.w_fr_grid, "z_grid": c.z_grid,
           "eval.epochs": c.eval.epochs, "rollouts.epochs": c.rollouts.epochs}
  for field, values in grids.items():
    if len(values) == 0:
      _fail(field, "empty grid")
  for field in ("eval.w_sr_grid", "eval.w_fr_grid"):
    if any(w < 0 for w in grids[field]):
      _fail(field, f"guidance weights must be >= 0, got {tuple(grids[field])}")
  if any(not 0.0 < z < 5.0 for z in c.z_grid):
    _fail("z_grid", f"z thresholds must lie in (0, 5), got {tuple(c.z_grid)}")


def _check_policy(c: ConfigDict) -> None:
  if c.policy.inference_dtype not in ("float32", "bfloat16"):
    _fail("policy.inference_dtype", f"must be 'float32' or 'bfloat16', got {c.policy.inference_dtype!r}")
  if c.policy.action_horizon > c.policy.pred_horizon:
    _fail("policy.action_horizon", f"T_a={c.policy.action_horizon} > T_p={c.policy.pred_horizon}")


def _check_epochs(c: ConfigDict) -> None:
  """Rolled-out and evaluated epochs are saved checkpoints, none beyond the last epoch."""
  saved = set(c.train.checkpoint_epochs)
  for field, epochs in (("rollouts.epochs", c.rollouts.epochs), ("eval.epochs", c.eval.epochs)):
    missing = [e for e in epochs if e not in saved]
    if missing:
      _fail(field, f"epochs {missing} are not in train.checkpoint_epochs {tuple(sorted(saved))}")
  if any(e > c.train.num_epochs for e in saved):
    _fail("train.checkpoint_epochs", f"epochs beyond train.num_epochs={c.train.num_epochs}")


def _check_counts(c: ConfigDict) -> None:
  """Episode counts, chunk sizes and step counts are >= 1."""
  _at_least_one({
      "demos.num_episodes": c.demos.num_episodes,
      "rollouts.episodes_per_checkpoint": c.rollouts.episodes_per_checkpoint,
      "eval.val_episodes": c.eval.val_episodes,
      "eval.test_episodes": c.eval.test_episodes,
      "eval.chunk": c.eval.chunk,
      "eval.ss_steps": c.eval.ss_steps,
      "mil.num_steps": c.mil.num_steps,
      "classifier.num_steps": c.classifier.num_steps,
  })


def _check_demos_source(c: ConfigDict) -> None:
  """The hdf5 file exists and its options come with it; the expert's batch size is >= 0."""
  path = str(c.demos.hdf5_path or "")
  if path and not os.path.isfile(path):
    _fail("demos.hdf5_path", f"no such file: {path}")
  for name in ("hdf5_obs_keys", "hdf5_filter_key"):
    if c.demos.get(name) and not path:
      _fail(f"demos.{name}", "set only with demos.hdf5_path (the file to read from)")
  if int(c.demos.batch_size) < 0:
    _fail("demos.batch_size", f"must be >= 0 (0 = all episodes at once), got {c.demos.batch_size}")


def _check_mil(c: ConfigDict) -> None:
  m = c.mil
  if not 0.0 <= m.val_fraction < 1.0:
    _fail("mil.val_fraction", f"must be in [0, 1), got {m.val_fraction}")
  if m.select not in ("last", "best_val"):
    _fail("mil.select", f"must be 'last' or 'best_val', got {m.select!r}")
  if m.select == "best_val" and not m.val_fraction > 0:
    _fail("mil.select", "'best_val' needs held-out bags: mil.val_fraction > 0")
  if not m.weight_decay >= 0:
    _fail("mil.weight_decay", f"must be >= 0, got {m.weight_decay}")
  if int(m.skip_calls) < 0:
    _fail("mil.skip_calls", f"must be >= 0, got {m.skip_calls}")


def _check_rates(c: ConfigDict) -> None:
  """The demos' training share and noise, and every learning rate."""
  if not 0.0 < c.demos.fraction <= 1.0:
    _fail("demos.fraction", f"must be in (0, 1], got {c.demos.fraction}")
  if c.demos.noise_std < 0:
    _fail("demos.noise_std", f"must be >= 0, got {c.demos.noise_std}")
  for field in ("train.learning_rate", "mil.learning_rate", "classifier.learning_rate"):
    section, name = field.split(".")
    if not c[section][name] > 0:
      _fail(field, f"must be > 0, got {c[section][name]}")


_CHECKS = (_check_task, _check_guidance, _check_videos, _check_evaluator, _check_branches, _check_grid,
           _check_policy, _check_epochs, _check_counts, _check_demos_source, _check_mil, _check_rates)


def validate_config(c: ConfigDict) -> None:
  """Checks a config once, before any work; raises ValueError naming the offending field."""
  for check in _CHECKS:
    check(c)
