"""The evaluated methods, selectable by name.

The paper's five:

| name        | guidance | schedule                      | stochastic sampling |
| ----------- | -------- | ----------------------------- | ------------------- |
| DP          | no       | -                             | no                  |
| DP-SS       | no       | -                             | M = 4 (ITPS)        |
| PPGuide-SS  | yes      | every step                    | M = 4               |
| PPGuide-CG  | yes      | every step ("constant")       | no                  |
| PPGuide     | yes      | even timesteps ("alternating")| no                  |

Variants (``ppguide_jax.guidance.steer`` / ``rerank``), all on the MIL-labelled guide classifier
unless named "Value-" (the action-value guide trained on branch outcomes, ``branches`` stage):

| name           | family   | objective                      | strength                 |
| -------------- | -------- | ------------------------------ | ------------------------ |
| PPGuide-notFR  | gradient | log P(SR), log(1 - P(FR))      | raw weights (w_sr, w_fr) |
| PPGuide-shift  | gradient | log P(SR), log(1 - P(FR))      | shift (RMS of x0_hat)    |
| PPGuide-x0     | x0       | log P(SR), log(1 - P(FR))      | shift                    |
| Rerank         | rerank   | log P(SR) - log P(FR) of N     | -                        |
| Value-shift    | gradient | log P(success)                 | shift                    |
| Value-rerank   | rerank   | log P(success) - log P(fail)   | -                        |

Controls (``ppguide_jax.guidance.controls``): the same method with its guide's direction replaced,
at every guided step, by a fresh random direction of the same per-sample RMS; the grid, the
schedule and the size are the guided method's. A guide helps only if it beats its control.

| name               | control of     |
| ------------------ | -------------- |
| PPGuide-random     | PPGuide        |
| PPGuide-shift-random | PPGuide-shift |
| Value-shift-random | Value-shift    |

On the fork only, ``PPGuide-truth`` is PPGuide with its classifier trained on the task's ground-truth
labels instead of the MIL's (stage ``truth``: SR at route A's fork calls, FR at failed route B's),
and ``PPGuide-truth-random`` its random control at the cell it chose.

``PPGuide-branch`` (any task, beyond the paper, no oracle) is PPGuide with its classifier trained on
labels from the branch outcomes instead of the MIL's (stage ``branch_labels``: a candidate is SR
when its continuation success is above its state's mean by ``branches.label_margin``, FR when
below); ``PPGuide-branch-random-call`` its control at the guide's measured shift.

The controls at the guide's measured shift, ``<method>-random-call`` (PPGuide, PPGuide-truth,
Value-shift): one random direction held over each policy call's denoising steps (a fresh one per
step partly cancels and can move the chunk 2-4 times less than the guide), its strength scaled at
the cell its source chose until its measured first-call chunk shift equals the source's there
(``evaluate.shift``: to within 3% where the shift grows with the strength; the scale and both
shifts stored in its file); test seeds only.

The tables' control, ``PPGuide-random-matched``, is PPGuide's control at the cell PPGuide chose on
the validation seeds (``cell_of``), run on the test seeds only: the control at the chosen cell's
strength, with no validation search of its own (which would pick the control's least harmful cell).

Gradient methods with the same (stochastic steps, attraction) share one compiled rollout: the
schedule mask, the weights, the repulsion and the strength form are traced per item.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ppguide_jax.diffusion.sampler import make_guide_mask

FAMILIES = ("none", "gradient", "x0", "rerank")


@dataclasses.dataclass(frozen=True)
class Method:
  """One evaluated method.

  Attributes:
    name: the table's name.
    guided: whether a guide (and a grid cell chosen on validation seeds) is involved.
    schedule: "none", "constant" or "alternating": on which denoising steps guidance applies.
    stochastic: ITPS stochastic sampling (M = eval.ss_steps inner steps).
    family: "none", "gradient" (classifier gradient at x_k), "x0" (through the predicted x0) or
      "rerank" (best of eval.rerank_candidates samples, no gradient).
    guide: "mil" (the z-threshold classifiers), "value" (the action-value guide), "truth" (the
      fork's ground-truth classifier, stage ``truth``) or "branch" (the paper's classifier on labels
      from the branch outcomes, stage ``branch_labels``).
    repulsion: "log_p" (the paper's -log P(FR)) or "log_not_p" (log(1 - P(FR))).
    strength: "weights" (raw w_sr, w_fr: eval.w_sr_grid x eval.w_fr_grid) or "shift" (the RMS
      change of x0_hat per guided step: eval.shift_grid, direction w_sr : w_fr = eval.sr_fr_ratio : 1).
    direction: "guide" (the guide's gradient), "random" (the random-direction control of the
      same size, ``guidance.controls.make_random_direction``) or "random_call" (one random direction
      per policy call, ``make_call_random_direction``, scaled to its ``cell_of`` source's measured
      shift).
    cell_of: the method whose validation-chosen cell this one runs on the test seeds ("" for its
      own grid search); that method runs first in the evaluation.
  """
  name: str
  guided: bool
  schedule: str
  stochastic: bool
  family: str = "gradient"
  guide: str = "mil"
  repulsion: str = "log_p"
  strength: str = "weights"
  direction: str = "guide"
  # The method whose chosen cell this one takes (no validation search of its own), or "".
  cell_of: str = ""

  def __post_init__(self):
    if self.direction == "random_call" and not self.cell_of:
      raise ValueError(f"method {self.name!r}: a random_call control is scaled to its source's measured shift, "
                       "so it needs cell_of (the source method)")

  def stochastic_steps(self, ss_steps: int) -> int:
    return ss_steps if self.stochastic else 1

  def guide_mask(self, num_train_steps: int, num_inference_steps: int | None = None) -> np.ndarray:
    """(S,) bool per-denoising-step mask of this method."""
    return make_guide_mask(self.schedule, num_train_steps, num_inference_steps)


METHODS = {
    m.name: m for m in (
        Method("DP", False, "none", False, family="none"),
        Method("DP-SS", False, "none", True, family="none"),
        Method("PPGuide-SS", True, "constant", True),
        Method("PPGuide-CG", True, "constant", False),
        Method("PPGuide", True, "alternating", False),
        Method("PPGuide-notFR", True, "alternating", False, repulsion="log_not_p"),
        Method("PPGuide-shift", True, "alternating", False, repulsion="log_not_p", strength="shift"),
        Method("PPGuide-x0", True, "alternating", False, family="x0", repulsion="log_not_p", strength="shift"),
        Method("Rerank", True, "none", False, family="rerank"),
        Method("Value-shift", True, "alternating", False, guide="value", repulsion="log_not_p", strength="shift"),
        Method("Value-rerank", True, "none", False, family="rerank", guide="value"),
        Method("PPGuide-random", True, "alternating", False, direction="random"),
        Method("PPGuide-shift-random", True, "alternating", False, repulsion="log_not_p", strength="shift",
               direction="random"),
        Method("Value-shift-random", True, "alternating", False, guide="value", repulsion="log_not_p",
               strength="shift", direction="random"),
        Method("PPGuide-random-matched", True, "alternating", False, direction="random", cell_of="PPGuide"),
        Method("PPGuide-truth", True, "alternating", False, guide="truth"),
        Method("PPGuide-truth-random", True, "alternating", False, guide="truth", direction="random",
               cell_of="PPGuide-truth"),
        Method("PPGuide-branch", True, "alternating", False, guide="branch"),
        Method("PPGuide-branch-random-call", True, "alternating", False, guide="branch", direction="random_call",
               cell_of="PPGuide-branch"),
        Method("PPGuide-random-call", True, "alternating", False, direction="random_call", cell_of="PPGuide"),
        Method("PPGuide-truth-random-call", True, "alternating", False, guide="truth", direction="random_call",
               cell_of="PPGuide-truth"),
        Method("Value-shift-random-call", True, "alternating", False, guide="value", repulsion="log_not_p",
               strength="shift", direction="random_call", cell_of="Value-shift"),
    )
}
# The paper's methods, the default evaluation set (existing work directories keep their fingerprints).
PAPER_METHODS = ("DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide")
# The tables' methods: the paper's five and PPGuide's random-direction control at its chosen cell.
TABLE_METHODS = PAPER_METHODS + ("PPGuide-random-matched",)


def get_method(name: str) -> Method:
  """Looks up a method by name; ValueError listing the valid names otherwise."""
  if name not in METHODS:
    raise ValueError(f"unknown method {name!r}; expected one of {list(METHODS)}")
  return METHODS[name]
