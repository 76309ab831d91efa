"""Stage report: Table I, results.csv and the plots (ppguide_jax.report does the work)."""
from __future__ import annotations

from ppguide_jax import report as report_lib
from ppguide_jax.sections import RunConfig


def stage_report(cfg: RunConfig, root: str, dirs: dict, timings: dict, out: str) -> dict:
  return report_lib.write_report(cfg, root, dirs, timings, out)


def about(cfg: RunConfig, env) -> str:
  return "Table I with 95% intervals and paired tests, results.csv and plots"
