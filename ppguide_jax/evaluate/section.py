"""The evaluation's settings: the run config's ``eval`` section (``grid`` reads it)."""
from __future__ import annotations

import dataclasses
import functools

from ppguide_jax import settings
from ppguide_jax.evaluate.methods import METHODS

Floats = tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Evaluation grid: methods x checkpoints x z x w_sr x w_fr x episodes.

  The defaults are the powered protocol: a small grid at 250 validation episodes per cell and
  checkpoint, and 1000 paired test episodes per method and checkpoint (minimum detectable paired
  difference about 5 points at 80% power if a third of the pairs are discordant; the report
  prints it).

  Attributes:
    epochs: the evaluated policy checkpoints.
    methods: in the order a partial run should measure them: the baseline, the paper's method,
      then the variants most likely to steer (a stronger shift, the action-value guide), then the
      rest (``evaluate.methods``).
    w_sr_grid, w_fr_grid: the raw guidance weights of the gradient methods' grid.
    scale_by_sigma: False: eq. 5's magnitudes (see guidance/steer.py).
    ss_steps: the stochastic-sampling methods' steps.
    val_episodes: per grid cell and checkpoint, to choose the cell.
    test_episodes: fresh seeds, to report the chosen cell.
    chunk: at most this many evaluation items (cell x episode) per compiled call and checkpoint,
      split evenly (a batch of items, not an action chunk). 1000 items x 2 checkpoints per call
      on 512 lanes per checkpoint: the test split in one call (its 1000 episodes refill 512
      lanes), a validation grid (250 or 500 items) in one call of the same shape (with lane
      refill its padding is never run): one compile per evaluator.
    z_choices: the z of z_grid the guided methods' grid uses (empty: all of them).
    shift_grid: "shift" methods (evaluate/methods.py): the RMS change of the predicted clean chunk per
      guided step, with the direction's mix w_sr : w_fr = sr_fr_ratio : 1.
    sr_fr_ratio: see shift_grid.
    rerank_candidates: N of the Rerank methods (each call samples N chunks: N times DP's cost).
    lanes: lane refill (ppguide_jax/rollout/lanes.py): each compiled call runs its items per
      checkpoint on ``lanes`` lanes, a lane whose episode ended (success or horizon) taking the
      next item, so finished episodes stop costing physics and sampling; an item's outcome is
      its own episode's, whichever lane ran it. 0: every item holds its own lane for the whole
      horizon (the fixed batch).
    baselines_on_val: DP and DP-SS also run on the validation seeds, so validation curves
      compare like with like.
  """
  epochs: tuple[int, ...] = (500, 550)
  methods: tuple[str, ...] = ("DP", "PPGuide", "PPGuide-shift", "Value-rerank", "Rerank", "Value-shift",
                              "PPGuide-CG", "PPGuide-x0", "DP-SS", "PPGuide-SS")
  w_sr_grid: Floats = (0.03,)
  w_fr_grid: Floats = (0.25, 0.35)
  scale_by_sigma: bool = False
  ss_steps: int = 4
  val_episodes: int = 250
  test_episodes: int = 1000
  chunk: int = 1000
  z_choices: Floats = settings.added((2.0,), as_before=())
  shift_grid: Floats = settings.added((0.03, 0.1), as_before=(0.03, 0.1))
  sr_fr_ratio: float = settings.added(0.1, as_before=0.1)
  rerank_candidates: int = settings.added(4, as_before=4)
  lanes: int = settings.added(512, as_before=0)
  baselines_on_val: bool = settings.added(True, as_before=False)

  def __post_init__(self):
    check = functools.partial(settings.check, owner=self)
    check(bool(self.methods), field="methods", msg="empty")
    for m in self.methods:
      check(m in METHODS, field="methods", msg=f"unknown method {m!r}; expected some of {list(METHODS)}")
      src = METHODS[m].cell_of if m in METHODS else ""
      check(not src or src in self.methods, field="methods",
            msg=f"{m!r} runs at the cell {src!r} chose, so {src!r} must be in eval.methods too")
    for name in ("w_sr_grid", "w_fr_grid", "epochs"):
      check(len(getattr(self, name)) > 0, field=name, msg="empty grid")
    for name in ("w_sr_grid", "w_fr_grid"):
      check(all(w >= 0 for w in getattr(self, name)), field=name,
            msg=f"guidance weights must be >= 0, got {tuple(getattr(self, name))}")
    check(all(s > 0 for s in self.shift_grid), field="shift_grid",
          msg=f"shifts must be > 0, got {tuple(self.shift_grid)}")
    check(self.sr_fr_ratio >= 0, field="sr_fr_ratio", msg=f"must be >= 0, got {self.sr_fr_ratio}")
    check(int(self.lanes) >= 0, field="lanes", msg=f"must be >= 0 (0 = no lane refill), got {self.lanes}")
    settings.check_at_least_one(self, "rerank_candidates", "val_episodes", "test_episodes", "chunk", "ss_steps")
