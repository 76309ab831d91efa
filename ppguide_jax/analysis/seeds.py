"""Paired comparisons of evaluated methods over several master seeds (training runs).

One training seed is an anecdote: the same config run with ``--config.seed`` 0, 1, 2 gives three
independent training runs (demos, policy, MIL, guides) and three sets of test seeds. Within a run
two methods are compared on the same test seeds (``stats.clustered_difference``: each test seed one
cluster over the evaluation checkpoints); pooled, every run's test seeds are their own clusters
(the runs' (C, E) outcomes concatenated along E), so the pooled interval counts 3 E independent
clusters and not 3 C E episodes.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ppguide_jax.analysis import stats


def load_tests(eval_dir: str, methods: Sequence[str]) -> dict:
  """{method: its evaluation file's arrays} for the methods whose ``<method>.npz`` exists in ``eval_dir``."""
  out = {}
  for m in methods:
    path = os.path.join(eval_dir, f"{m}.npz")
    if os.path.exists(path):
      with np.load(path) as f:
        out[m] = {k: f[k] for k in f.files}
  return out


OUTCOMES = ("success", "route_a")


def outcome(arrays: dict, name: str = "success") -> np.ndarray | None:
  """(C, E) bool test outcome of one method's evaluation file: "success" (``test``) or "route_a"
  (the episode took route A: ``test_route`` > 0, on a task that reports its route; None without it)."""
  if name == "success":
    return np.asarray(arrays["test"], bool)
  if name == "route_a":
    return np.asarray(arrays["test_route"]) > 0 if "test_route" in arrays else None
  raise ValueError(f"outcome must be one of {OUTCOMES}, got {name!r}")


def compare(runs: Sequence[dict], method: str, base: str, name: str = "success") -> dict:
  """``method`` against ``base`` per run and pooled over the runs that have both.

  Args:
    runs: one ``load_tests`` dict per master seed.
    name: the outcome compared (``outcome``).
  Returns:
    {"per_seed": [clustered difference or None per run], "pooled": the pooled one or None,
     "success": [mean outcome of ``method`` per run or None], "runs": how many runs had both}.
  """
  per, a, b, succ = [], [], [], []
  for r in runs:
    x = outcome(r[method], name) if method in r else None
    y = outcome(r[base], name) if base in r else None
    succ.append(float(np.mean(x)) if x is not None else None)
    if x is not None and y is not None:
      per.append(stats.clustered_difference(y, x))
      a.append(y)
      b.append(x)
    else:
      per.append(None)
  pooled = stats.clustered_difference(np.concatenate(a, 1), np.concatenate(b, 1)) if a else None
  return {"per_seed": per, "pooled": pooled, "success": succ, "runs": len(a)}


def _points(d: dict | None) -> str:
  if d is None:
    return "-"
  return f"{100 * d['diff']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]"


def markdown(runs: Sequence[dict], pairs: Sequence[tuple[str, str]], seeds: Sequence[int],
             name: str = "success") -> list[str]:
  """A table: one row per (method, base) pair, its paired difference of outcome ``name`` per seed and pooled."""
  head = " | ".join(f"seed {s}" for s in seeds)
  lines = [f"| comparison | {head} | pooled |", "| --- | " + " | ".join("---" for _ in seeds) + " | --- |"]
  for m, base in pairs:
    c = compare(runs, m, base, name)
    lines.append(f"| {m} - {base} | " + " | ".join(_points(d) for d in c["per_seed"]) + f" | {_points(c['pooled'])} |")
  return lines


def has_outcome(runs: Sequence[dict], name: str) -> bool:
  """Whether any method of any run has outcome ``name`` (route A: only a task that reports its route)."""
  return any(outcome(a, name) is not None for r in runs for a in r.values())


def success_lines(runs: Sequence[dict], methods: Sequence[str], seeds: Sequence[int],
                  name: str = "success") -> list[str]:
  """A table of each method's mean test outcome ``name`` per seed and pooled (all runs' episodes)."""
  lines = ["| method | " + " | ".join(f"seed {s}" for s in seeds) + " | pooled |",
           "| --- | " + " | ".join("---" for _ in seeds) + " | --- |"]
  for m in methods:
    vals = [outcome(r[m], name) if m in r else None for r in runs]
    cells = [f"{100 * v.mean():.1f}%" if v is not None else "-" for v in vals]
    have = [v for v in vals if v is not None]
    pooled = f"{100 * np.concatenate([v.ravel() for v in have]).mean():.1f}%" if have else "-"
    lines.append(f"| {m} | " + " | ".join(cells) + f" | {pooled} |")
  return lines


def shift_lines(runs: Sequence[dict], seeds: Sequence[int]) -> list[str]:
  """Each held random control's measured first-call shift against its guide's, per seed."""
  names = sorted({m for r in runs for m, a in r.items() if "shift_scale" in a})
  lines = []
  for m in names:
    per = [f"seed {s}: {float(r[m]['shift_control']):.4f} vs {float(r[m]['shift_guide']):.4f} "
           f"(x{float(r[m]['shift_scale']):.3g})" for s, r in zip(seeds, runs) if m in r]
    lines.append(f"- {m} (control vs guide, strength factor): " + "; ".join(per))
  return lines


def route_lines(runs: Sequence[dict], methods: Sequence[str]) -> list[str]:
  """Pooled over the runs, per method: the share of test episodes on route A, on route B and on
  neither (the fork never reached), and the success on each route. Success on route A is the
  ceiling's estimate: what the policy would score if every episode took route A."""
  lines = ["| method | route A | success on A | route B | success on B | no route |",
           "| --- | --- | --- | --- | --- | --- |"]
  share = lambda m: f"{100 * m.mean():.1f}%"
  rate = lambda ok, m: f"{100 * ok[m].mean():.1f}% ({int(m.sum())})" if m.any() else "-"
  for m in methods:
    have = [r[m] for r in runs if m in r and "test_route" in r[m]]
    if not have:
      continue
    route = np.concatenate([np.asarray(a["test_route"]).ravel() for a in have])
    ok = np.concatenate([np.asarray(a["test"], bool).ravel() for a in have])
    a, b = route > 0, route < 0
    lines.append(f"| {m} | {share(a)} | {rate(ok, a)} | {share(b)} | {rate(ok, b)} | {share(~a & ~b)} |")
  return lines
