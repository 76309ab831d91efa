"""The five evaluated methods, selectable by name.

| name        | guidance | schedule                      | stochastic sampling |
| ----------- | -------- | ----------------------------- | ------------------- |
| DP          | no       | -                             | no                  |
| DP-SS       | no       | -                             | M = 4 (ITPS)        |
| PPGuide-SS  | yes      | every step                    | M = 4               |
| PPGuide-CG  | yes      | every step ("constant")       | no                  |
| PPGuide     | yes      | even timesteps ("alternating")| no                  |

The guidance schedule is a traced per-step mask and M is static, so DP, PPGuide-CG and PPGuide
run through one compiled rollout, and DP-SS and PPGuide-SS through another.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ppguide_jax.diffusion.sampler import make_guide_mask


@dataclasses.dataclass(frozen=True)
class Method:
  name: str
  guided: bool
  schedule: str  # "none", "constant" or "alternating"
  stochastic: bool

  def stochastic_steps(self, ss_steps: int) -> int:
    return ss_steps if self.stochastic else 1

  def guide_mask(self, num_train_steps: int, num_inference_steps: int | None = None) -> np.ndarray:
    """(S,) bool per-denoising-step mask of this method."""
    return make_guide_mask(self.schedule, num_train_steps, num_inference_steps)


METHODS = {
    m.name: m for m in (
        Method("DP", False, "none", False),
        Method("DP-SS", False, "none", True),
        Method("PPGuide-SS", True, "constant", True),
        Method("PPGuide-CG", True, "constant", False),
        Method("PPGuide", True, "alternating", False),
    )
}


def get_method(name: str) -> Method:
  """Looks up a method by name; ValueError listing the valid names otherwise."""
  if name not in METHODS:
    raise ValueError(f"unknown method {name!r}; expected one of {list(METHODS)}")
  return METHODS[name]
