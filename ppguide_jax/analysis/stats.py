"""Paired comparisons of success rates on the same seeds: intervals, p-values, power.

Every method of an evaluation runs on the same test seeds as DP (same initial states, same
sampler noise where the method does not change it), so a method's difference to DP is a paired
difference: its uncertainty comes from the discordant episodes only.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

Z95 = 1.959964
Z80 = 0.841621  # one-sided z of 80% power


def paired_difference(base: np.ndarray, other: np.ndarray, z: float = Z95) -> dict:
  """Mean paired difference other - base of binary outcomes on the same seeds, with its interval.

  Args:
    base, other: (n,) bool outcomes of the same n episodes.
    z: normal quantile of the interval (default 95%).

  Returns:
    dict: diff (other - base success rate), ci_low, ci_high (Wald interval of the mean of the
    paired differences d_i = other_i - base_i, se = sd(d) / sqrt(n), sd with ddof = 1),
    n, n_better (other succeeds, base fails), n_worse, and mde, the minimum detectable
    difference at this n (two-sided 5%, 80% power): (1.96 + 0.84) sd(d) / sqrt(n), with sd(d)
    floored at that of one discordant pair in 20 so that a run without discordance still says
    something.
  """
  base, other = np.asarray(base, bool), np.asarray(other, bool)
  if base.shape != other.shape or base.ndim != 1:
    raise ValueError(f"paired outcomes must be two (n,) arrays, got {base.shape} and {other.shape}")
  n = base.size
  if n < 2:
    raise ValueError(f"need at least 2 paired episodes, got {n}")
  d = other.astype(np.float64) - base.astype(np.float64)
  mean, sd = float(d.mean()), float(d.std(ddof=1))
  se = sd / math.sqrt(n)
  sd_floor = math.sqrt(0.05)  # 1 discordant episode in 20
  mde = (Z95 + Z80) * max(sd, sd_floor) / math.sqrt(n)
  return {"diff": mean, "ci_low": mean - z * se, "ci_high": mean + z * se, "n": int(n),
          "n_better": int(np.sum(other & ~base)), "n_worse": int(np.sum(~other & base)), "mde": mde}


def expected_mde(n: int, discordance: float = 1 / 3) -> float:
  """The MDE of ``paired_difference`` (5% two-sided, 80% power) expected at n paired episodes when
  a share ``discordance`` of the pairs is discordant and the difference is small:
  (1.96 + 0.84) sqrt(discordance) / sqrt(n). ``episodes_for_mde`` is its inverse."""
  return (Z95 + Z80) * math.sqrt(discordance) / math.sqrt(max(int(n), 1))


def episodes_for_mde(target: float, discordance: float = 1 / 3) -> int:
  """Paired episodes at which the MDE of ``paired_difference`` (5% two-sided, 80% power) is
  ``target``, when a share ``discordance`` of the pairs is discordant and the difference is small
  (sd(d) = sqrt(discordance)): n = ((1.96 + 0.84) sqrt(discordance) / target)^2, rounded up."""
  if not 0 < target < 1 or not 0 < discordance <= 1:
    raise ValueError(f"need 0 < target < 1 and 0 < discordance <= 1, got {target}, {discordance}")
  return math.ceil(((Z95 + Z80) * math.sqrt(discordance) / target) ** 2)


def holm(p_values: Sequence[float]) -> list[float]:
  """Holm-Bonferroni adjusted p-values (same order as given; NaN entries are left out and kept NaN)."""
  p = np.asarray(p_values, np.float64)
  idx = [i for i in range(p.size) if np.isfinite(p[i])]
  order = sorted(idx, key=lambda i: p[i])
  m = len(order)
  out = np.full(p.size, np.nan)
  running = 0.0
  for rank, i in enumerate(order):
    running = max(running, min(1.0, (m - rank) * p[i]))
    out[i] = running
  return out.tolist()


def clustered_difference(base: np.ndarray, other: np.ndarray, z: float = Z95) -> dict:
  """Paired difference of success pooled over checkpoints that share their test seeds.

  The C checkpoints of an evaluation run on the same E seeds, and their outcomes on a seed
  correlate (the initial state sets much of the outcome), so the C x E outcomes are not C x E
  independent pairs. Each seed is one cluster: its outcomes are averaged over the checkpoints,
  d_e = mean_c other[c, e] - mean_c base[c, e], and the interval is the Wald interval of the mean
  of the E values d_e. With C = 1 this is ``paired_difference``.

  Args:
    base, other: (C, E) bool outcomes on the same E seeds at each of C checkpoints.
    z: normal quantile of the interval (default 95%).

  Returns:
    dict: diff, ci_low, ci_high, n (seeds), se.
  """
  base, other = np.asarray(base, np.float64), np.asarray(other, np.float64)
  if base.shape != other.shape or base.ndim != 2:
    raise ValueError(f"pooled outcomes must be two (C, E) arrays, got {base.shape} and {other.shape}")
  if base.shape[1] < 2:
    raise ValueError(f"need at least 2 paired seeds, got {base.shape[1]}")
  d = other.mean(0) - base.mean(0)
  mean, se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))
  return {"diff": mean, "ci_low": mean - z * se, "ci_high": mean + z * se, "n": int(d.size), "se": se}


def clustered_wilson(seed_means: np.ndarray, z: float = Z95) -> tuple[float, float]:
  """95% interval of a success rate pooled over checkpoints that share their seeds.

  ``seed_means`` (E,) holds each seed's success averaged over the checkpoints (its outcomes
  correlate). The Wilson score interval is taken at the effective sample size
  n_eff = p (1 - p) / se^2 of the per-seed means (the seeds' design effect), so it never collapses
  to a point: where every seed has the same mean (se = 0, e.g. no success at all) n_eff = E, the
  Wilson interval of E independent seeds. With one checkpoint n_eff = E - 1 (the per-seed
  variance's ddof).
  """
  m = np.asarray(seed_means, np.float64)
  if m.ndim != 1 or m.size < 2:
    raise ValueError(f"need (E,) per-seed means with E >= 2, got shape {m.shape}")
  p = float(m.mean())
  se = float(m.std(ddof=1) / math.sqrt(m.size))
  n = p * (1 - p) / se ** 2 if se > 0 and 0 < p < 1 else float(m.size)
  return wilson(p, n, z)


def wilson(p: float, n: float, z: float = Z95) -> tuple[float, float]:
  """The Wilson score interval of a proportion ``p`` observed over ``n`` (possibly effective) trials."""
  denom = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)
