"""Experiment configuration: the shared structure of ``configs/<task>.py`` and its validation.

A task config file calls ``base_config(task, preset)`` and overrides a few fields. Presets:
  "full"  (default) the paper's protocol: reference network, 100 DDPM steps, rollouts of
          epochs 250..450, evaluation at 500 and 550, 200 test episodes per cell.
  "hetero" as full, evaluated on much later checkpoints (1300..1600), the guide still trained
          on rollouts of 250..450 (the paper's heterogeneous setting).
  "smoke" CPU, the whole pipeline in minutes: tiny networks, few episodes.
  "ci"    smaller still, for the end-to-end test.
"""
from __future__ import annotations

import os

import ml_collections

from ppguide_jax.methods import METHODS, PAPER_METHODS

PRESETS = ("full", "hetero", "smoke", "ci")


# Episode horizons of the CPU presets: square's are cut to what its expert (at most 76 steps) and
# a weak policy need; every other task keeps its default horizon, which its longer expert needs
# (transport ~270 steps, kitchen ~265, coffee_prep ~225: a 200-step cut would leave no demos).
_CPU_HORIZONS = {"square": {"smoke": 120, "ci": 100}}


def did_you_mean(name: str, choices) -> str:
  """' (did you mean X?)' for the closest of ``choices`` to a misspelt ``name``, else ''."""
  import difflib
  close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
  return f" (did you mean {close[0]!r}?)" if close else ""


def base_config(task: str, preset: str = "full") -> ml_collections.ConfigDict:
  """Returns a fresh config for ``task`` at ``preset`` (see the module docstring)."""
  if preset not in PRESETS:
    raise ValueError(f"unknown preset {preset!r}{did_you_mean(preset, PRESETS)}; expected one of {PRESETS}")
  c = ml_collections.ConfigDict()
  c.task = task
  c.preset = preset
  c.seed = 0
  # Deterministic XLA:GPU kernels (ppguide_jax/runtime.py): same config and seed, same numbers on
  # the GPU too. Set False to trade that for the speed of XLA's default GPU kernels.
  c.deterministic = True
  # Overrides of the task's default_config() (e.g. episode_length).
  c.env = ml_collections.ConfigDict()

  # Expert demonstrations; the base policy trains on `fraction` of the successful ones.
  c.demos = ml_collections.ConfigDict()
  c.demos.num_episodes = 200
  c.demos.noise_std = 0.1
  c.demos.fraction = 0.1
  # Episodes per compiled expert rollout (0 = all at once). The CPU presets use 50: jaxlib 0.10's
  # batched CPU Cholesky (MJX's Newton solver) was seen to deadlock at 100+ parallel episodes.
  c.demos.batch_size = 0
  # A low-dim robomimic-format file to train on instead of the scripted expert's demos (""):
  # its obs keys in order (empty: the order the file stores) and an optional mask/ split.
  c.demos.hdf5_path = ""
  c.demos.hdf5_obs_keys = ()
  c.demos.hdf5_filter_key = ""

  # Base diffusion policy (Diffusion Policy's low-dim CNN defaults).
  c.policy = ml_collections.ConfigDict()
  c.policy.obs_horizon = 2
  c.policy.pred_horizon = 16
  c.policy.action_horizon = 8
  c.policy.down_dims = (256, 512, 1024)
  c.policy.diffusion_step_embed_dim = 256
  c.policy.kernel_size = 5
  c.policy.n_groups = 8
  c.policy.num_train_steps = 100
  c.policy.schedule = "squaredcos_cap_v2"
  c.policy.sampler = "ddpm"
  c.policy.num_inference_steps = ml_collections.config_dict.placeholder(int)
  c.policy.conv_impl = "im2col"
  # Computation dtype of the U-Net when sampling (rollouts, evaluation): "float32" or "bfloat16"
  # (bf16 matmuls and activations; GroupNorm statistics, sampler update and eps in float32).
  # Training is float32 either way, so this field does not re-train the policy.
  c.policy.inference_dtype = "float32"

  c.train = ml_collections.ConfigDict()
  c.train.num_epochs = 550
  c.train.checkpoint_epochs = (250, 300, 350, 400, 450, 500, 550)
  c.train.batch_size = 256
  c.train.learning_rate = 1e-4
  c.train.weight_decay = 1e-6
  c.train.warmup_steps = 500
  c.train.resume_every = 50

  # Rollouts of early checkpoints: the MIL's training bags.
  c.rollouts = ml_collections.ConfigDict()
  c.rollouts.epochs = (250, 300, 350, 400, 450)
  c.rollouts.episodes_per_checkpoint = 100

  # Gated-attention MIL and the z-score relabelling grid.
  c.mil = ml_collections.ConfigDict()
  c.mil.encoder_dims = (256,)
  c.mil.attention_dim = 128
  c.mil.num_steps = 2000
  c.mil.learning_rate = 1e-3
  c.mil.weight_decay = 1e-4  # coupled L2, as the reference's torch Adam(weight_decay=1e-4)
  # Share of the bags held out of MIL training (a seeded random split) to measure how well its
  # success prediction generalises: train accuracy 1.0 next to a held-out one near the majority
  # share means the MIL memorised its bags and its attention is not to be trusted. Held-out bags
  # still get attention and labels. 0 trains on every bag and measures nothing.
  c.mil.val_fraction = 0.2
  # Which parameters label the instances: "last" (after num_steps updates, the paper's fixed
  # schedule) or "best_val" (those of the step with the lowest held-out BCE: early stopping,
  # needs val_fraction > 0). The stage summary gives the held-out curve's minimum either way.
  c.mil.select = "last"
  # Mask the first calls of every bag out of the MIL, relabelling and classifier training
  # (0 = the paper's bags; see pipeline.load_bags for why 1 is worth trying).
  c.mil.skip_calls = 0
  c.z_grid = (1.5, 1.75, 2.0, 2.25)

  # Guide classifiers, one per z threshold, trained in one vmapped call.
  c.classifier = ml_collections.ConfigDict()
  c.classifier.hidden_dims = (256, 256)
  c.classifier.num_steps = 3000
  c.classifier.batch_size = 512
  c.classifier.learning_rate = 1e-3
  c.classifier.imbalance = "weighted"
  c.classifier.noise_actions = True  # train on noised chunks x_k at random diffusion steps
  # "paper": PPGuide's classifier (clean chunks, no step input, plain cross-entropy: imbalance and
  # noise_actions are then ignored); "noise_aware": noised chunks with k as input, `imbalance` as
  # set (this library's earlier default; a config without the field means it).
  c.classifier.mode = "paper"

  # Counterfactual branch rollouts (ppguide_jax/branch.py, the `branches` stage after
  # `classifiers`): from `num_states` states along the rollouts of checkpoint `epoch`, at relative
  # positions `positions` of the episodes, `num_candidates` policy chunks each, executed and
  # continued with the unguided policy under `num_continuations` seeds. Gives the ground truth
  # of whether the action matters and whether the guide ranks actions, and trains the
  # action-value guide of the Value-* methods.
  c.branches = ml_collections.ConfigDict()
  c.branches.enabled = True
  c.branches.epoch = 450
  c.branches.num_states = 200
  c.branches.num_candidates = 8
  c.branches.num_continuations = 4
  c.branches.positions = (0.1, 0.3, 0.5, 0.7, 0.9)
  c.branches.chunk = 64  # states per compiled call (each state runs num_candidates x num_continuations lanes)
  c.branches.value_steps = 2000  # Adam steps of the action-value guide
  c.branches.value_hidden_dims = (256, 256)

  # Evaluation grid: methods x checkpoints x z x w_sr x w_fr x episodes.
  c.eval = ml_collections.ConfigDict()
  c.eval.epochs = (500, 550)
  c.eval.methods = PAPER_METHODS
  c.eval.w_sr_grid = (0.0, 0.03)
  c.eval.w_fr_grid = (0.25, 0.3, 0.35)
  c.eval.scale_by_sigma = False  # eq. 5's magnitudes (see guidance/steer.py)
  c.eval.ss_steps = 4
  c.eval.val_episodes = 50  # per grid cell and checkpoint, to choose the cell
  c.eval.test_episodes = 200  # fresh seeds, to report the chosen cell
  c.eval.chunk = 1024  # at most this many rollout items (cell x episode) per compiled call and checkpoint, split evenly
  # The guided methods' grid uses these z of z_grid (empty: all of them).
  c.eval.z_choices = ()
  # "shift" methods (methods.py): the RMS change of the predicted clean chunk per guided step,
  # with the direction's mix w_sr : w_fr = sr_fr_ratio : 1.
  c.eval.shift_grid = (0.03, 0.1)
  c.eval.sr_fr_ratio = 0.1
  c.eval.rerank_candidates = 4  # N of the Rerank methods (each call samples N chunks: N times DP's cost)
  # Lane refill (ppguide_jax/lanes.py): each compiled call runs its `chunk` items per checkpoint on
  # `lanes` lanes, a lane whose episode ended (success or horizon) taking the next item, so finished
  # episodes stop costing physics and sampling; an item's outcome is its own episode's, whichever
  # lane ran it. 0: every item holds its own lane for the whole horizon (the fixed batch).
  c.eval.lanes = 512
  # DP and DP-SS also run on the validation seeds, so validation curves compare like with like.
  c.eval.baselines_on_val = True

  # Videos (stage `videos`, after `evaluation`): per method of `methods`, the first `per_outcome`
  # successful and failed test episodes on the first evaluation checkpoint, re-run and rendered
  # with MuJoCo's renderer (EGL, else OSMesa, or MUJOCO_GL's backend) into the report; without
  # a GL backend the report says why none was rendered. Off on the CPU presets.
  c.videos = ml_collections.ConfigDict()
  c.videos.enabled = preset in ("full", "hetero")
  c.videos.methods = ("DP", "PPGuide")  # one compiled episode serves both
  c.videos.per_outcome = 1
  c.videos.fps = 20.0
  c.videos.stride = 2  # every 2nd env step (played at fps / stride)
  c.videos.width = 320
  c.videos.height = 240

  if preset in ("full", "hetero"):
    # The powered protocol: a small grid at 250 validation episodes per cell and checkpoint, and
    # 1000 paired test episodes per method and checkpoint (minimum detectable paired difference
    # about 5 points at 80% power if a third of the pairs are discordant; the report prints it).
    # In the order a partial run should measure them: the baseline, the paper's method, then the
    # variants most likely to steer (a stronger shift, the action-value guide), then the rest.
    c.eval.methods = ("DP", "PPGuide", "PPGuide-shift", "Value-rerank", "Rerank", "Value-shift", "PPGuide-CG",
                      "PPGuide-x0", "DP-SS", "PPGuide-SS")
    c.eval.z_choices = (2.0,)
    c.eval.w_sr_grid = (0.03,)
    c.eval.w_fr_grid = (0.25, 0.35)
    c.eval.val_episodes = 250
    c.eval.test_episodes = 1000
    # 1000 items x 2 checkpoints per compiled call on 512 lanes per checkpoint: the test split in one
    # call (its 1000 episodes refill 512 lanes), a validation grid (250 or 500 items) in one call of
    # the same shape (with lane refill its padding is never run): one compile per evaluator.
    c.eval.chunk = 1000
    c.eval.lanes = 512
  if preset == "hetero":
    c.train.num_epochs = 1600
    c.train.checkpoint_epochs = (250, 300, 350, 400, 450, 1300, 1400, 1500, 1600)
    c.eval.epochs = (1300, 1400, 1500, 1600)
  elif preset in ("smoke", "ci"):
    c.demos.batch_size = 50
    # No lane refill on the CPU presets: each compiled call holds all its items at once (nothing to
    # refill), and the refill loop's compile cost 40 s more than the fixed batch's on 2 cores.
    c.eval.lanes = 0
    c.policy.down_dims = (32, 64, 128) if preset == "smoke" else (16, 32)
    c.policy.diffusion_step_embed_dim = 32 if preset == "smoke" else 16
    c.policy.num_train_steps = 20 if preset == "smoke" else 10
    c.train.warmup_steps = 50 if preset == "smoke" else 5
    c.train.learning_rate = 1e-3
    c.mil.encoder_dims, c.mil.attention_dim = (64,), 32
    c.classifier.hidden_dims = (64, 64)
    c.classifier.batch_size = 256
    if task in _CPU_HORIZONS:
      c.env.episode_length = _CPU_HORIZONS[task][preset]
    if preset == "smoke":
      c.eval.chunk = 16  # divides every item count below: one compiled shape, no padded work
      c.demos.num_episodes = 100
      # Measured on 2 CPU cores: batch 64 x 11 steps/epoch reaches 19-25% success by epoch 100-200
      # with this tiny network (batch 256 x 3 steps/epoch for 150 epochs stayed at 0%).
      c.train.batch_size = 64
      c.train.num_epochs = 200
      c.train.checkpoint_epochs = (100, 125, 150, 175, 200)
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
      # A stated subset of the paper's five methods, in one compiled evaluator: the stochastic-
      # sampling pair (DP-SS, PPGuide-SS) needs a second compile and 4x the sampling, which cost
      # 3 of the 10 minutes of a 2-core first run (2026-12-15); the ci and full presets run them.
      c.eval.methods = ("DP", "PPGuide-CG", "PPGuide")
    else:
      c.demos.num_episodes = 8
      c.demos.fraction = 0.5
      c.train.num_epochs = 6
      c.train.checkpoint_epochs = (2, 4, 6)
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


def config_from_dict(d: dict) -> ml_collections.ConfigDict:
  """The inverse of the pipeline's ``config.json``: nested dicts -> ConfigDict, lists -> tuples.

  ``pipeline.fingerprints`` of the result equal those of the config that wrote the JSON.
  """
  def conv(v):
    if isinstance(v, dict):
      return ml_collections.ConfigDict({k: conv(x) for k, x in v.items()})
    if isinstance(v, list):
      return tuple(conv(x) for x in v)
    return v
  return conv(d)


def validate_config(c: ml_collections.ConfigDict) -> None:
  """Checks a config once, before any work; raises ValueError naming the offending field."""
  from ppguide_jax.envs import list_envs

  def fail(field, msg):
    raise ValueError(f"config.{field}: {msg}")

  if c.task not in list_envs():
    fail("task", f"unknown task {c.task!r}{did_you_mean(c.task, list_envs())}; registered: {list_envs()}")
  if not c.eval.methods:
    fail("eval.methods", "empty")
  if c.classifier.get("mode", "noise_aware") not in ("paper", "noise_aware"):
    fail("classifier.mode", f"must be 'paper' or 'noise_aware', got {c.classifier.mode!r}")
  for z in c.eval.get("z_choices", ()):
    if not any(abs(z - g) < 1e-9 for g in c.z_grid):
      fail("eval.z_choices", f"{z} is not in z_grid {tuple(c.z_grid)}")
  if any(not s > 0 for s in c.eval.get("shift_grid", (0.03,))):
    fail("eval.shift_grid", f"shifts must be > 0, got {tuple(c.eval.shift_grid)}")
  if not c.eval.get("sr_fr_ratio", 0.1) >= 0:
    fail("eval.sr_fr_ratio", f"must be >= 0, got {c.eval.sr_fr_ratio}")
  vid = c.get("videos")
  if vid is not None and vid.enabled:
    for m in vid.methods:
      if m not in tuple(c.eval.methods):
        fail("videos.methods", f"{m!r} is not one of eval.methods {tuple(c.eval.methods)}")
    for name in ("per_outcome", "stride", "width", "height"):
      if int(vid[name]) < 1:
        fail(f"videos.{name}", f"must be >= 1, got {vid[name]}")
    if not vid.fps > 0:
      fail("videos.fps", f"must be > 0, got {vid.fps}")
  if int(c.eval.get("lanes", 0)) < 0:
    fail("eval.lanes", f"must be >= 0 (0 = no lane refill), got {c.eval.lanes}")
  if int(c.eval.get("rerank_candidates", 1)) < 1:
    fail("eval.rerank_candidates", f"must be >= 1, got {c.eval.rerank_candidates}")
  uses_value = any(METHODS[m].guide == "value" for m in c.eval.methods if m in METHODS)
  b = c.get("branches")
  if uses_value and not (b is not None and b.enabled):
    fail("branches.enabled", "the Value-* methods need the branches stage (its action-value guide)")
  if b is not None and b.enabled:
    for name in ("num_states", "num_candidates", "num_continuations", "chunk", "value_steps"):
      if int(b[name]) < 1:
        fail(f"branches.{name}", f"must be >= 1, got {b[name]}")
    if b.epoch not in tuple(c.rollouts.epochs):
      fail("branches.epoch", f"{b.epoch} is not a rollout checkpoint (rollouts.epochs {tuple(c.rollouts.epochs)})")
    if not b.positions or any(not 0.0 <= q < 1.0 for q in b.positions):
      fail("branches.positions", f"relative call positions must lie in [0, 1), got {tuple(b.positions)}")
  for m in c.eval.methods:
    if m not in METHODS:
      fail("eval.methods", f"unknown method {m!r}; expected some of {list(METHODS)}")
  for field in ("eval.w_sr_grid", "eval.w_fr_grid", "z_grid", "eval.epochs", "rollouts.epochs"):
    values = c[field.split(".")[0]][field.split(".")[1]] if "." in field else c[field]
    if len(values) == 0:
      fail(field, "empty grid")
  for field, grid in (("eval.w_sr_grid", c.eval.w_sr_grid), ("eval.w_fr_grid", c.eval.w_fr_grid)):
    if any(w < 0 for w in grid):
      fail(field, f"guidance weights must be >= 0, got {tuple(grid)}")
  if any(not 0.0 < z < 5.0 for z in c.z_grid):
    fail("z_grid", f"z thresholds must lie in (0, 5), got {tuple(c.z_grid)}")
  if c.policy.get("inference_dtype", "float32") not in ("float32", "bfloat16"):
    fail("policy.inference_dtype", f"must be 'float32' or 'bfloat16', got {c.policy.inference_dtype!r}")
  if c.policy.action_horizon > c.policy.pred_horizon:
    fail("policy.action_horizon", f"T_a={c.policy.action_horizon} > T_p={c.policy.pred_horizon}")
  saved = set(c.train.checkpoint_epochs)
  for field, epochs in (("rollouts.epochs", c.rollouts.epochs), ("eval.epochs", c.eval.epochs)):
    missing = [e for e in epochs if e not in saved]
    if missing:
      fail(field, f"epochs {missing} are not in train.checkpoint_epochs {tuple(sorted(saved))}")
  if any(e > c.train.num_epochs for e in saved):
    fail("train.checkpoint_epochs", f"epochs beyond train.num_epochs={c.train.num_epochs}")
  for field, value in (("demos.num_episodes", c.demos.num_episodes),
                       ("rollouts.episodes_per_checkpoint", c.rollouts.episodes_per_checkpoint),
                       ("eval.val_episodes", c.eval.val_episodes), ("eval.test_episodes", c.eval.test_episodes),
                       ("eval.chunk", c.eval.chunk), ("eval.ss_steps", c.eval.ss_steps),
                       ("mil.num_steps", c.mil.num_steps), ("classifier.num_steps", c.classifier.num_steps)):
    if int(value) < 1:
      fail(field, f"must be >= 1, got {value}")
  path = str(c.demos.get("hdf5_path", "") or "")
  if path and not os.path.isfile(path):
    fail("demos.hdf5_path", f"no such file: {path}")
  for name in ("hdf5_obs_keys", "hdf5_filter_key"):
    if c.demos.get(name) and not path:
      fail(f"demos.{name}", "set only with demos.hdf5_path (the file to read from)")
  if int(c.demos.batch_size) < 0:
    fail("demos.batch_size", f"must be >= 0 (0 = all episodes at once), got {c.demos.batch_size}")
  if not 0.0 <= c.mil.val_fraction < 1.0:
    fail("mil.val_fraction", f"must be in [0, 1), got {c.mil.val_fraction}")
  if c.mil.select not in ("last", "best_val"):
    fail("mil.select", f"must be 'last' or 'best_val', got {c.mil.select!r}")
  if c.mil.select == "best_val" and not c.mil.val_fraction > 0:
    fail("mil.select", "'best_val' needs held-out bags: mil.val_fraction > 0")
  if not c.mil.weight_decay >= 0:
    fail("mil.weight_decay", f"must be >= 0, got {c.mil.weight_decay}")
  if int(c.mil.skip_calls) < 0:
    fail("mil.skip_calls", f"must be >= 0, got {c.mil.skip_calls}")
  if not 0.0 < c.demos.fraction <= 1.0:
    fail("demos.fraction", f"must be in (0, 1], got {c.demos.fraction}")
  if c.demos.noise_std < 0:
    fail("demos.noise_std", f"must be >= 0, got {c.demos.noise_std}")
  for field in ("train.learning_rate", "mil.learning_rate", "classifier.learning_rate"):
    section, name = field.split(".")
    if not c[section][name] > 0:
      fail(field, f"must be > 0, got {c[section][name]}")
