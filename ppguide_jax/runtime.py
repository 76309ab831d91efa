"""Process-level settings that must be made before JAX starts its backends.

GPU runs of the rollouts are not reproducible by default: measured on one H100 (JAX 0.11.2), DP
on the same trained square checkpoint and the same 200 test seeds succeeded in 102, 111 and 114
episodes in three runs of the same program (benchmarks/RESULTS.md). Closed-loop rollouts are
chaotic, so the last-bit differences of XLA:GPU's non-deterministic kernels (atomics in scatters
and reductions, autotuned algorithm choices) flip whole episodes. XLA's
``--xla_gpu_deterministic_ops=true`` asks for deterministic kernels; the sweep sets it by default
(``config.deterministic``). It has no effect on CPU, which is deterministic already.
"""
from __future__ import annotations

import logging
import os

DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"


def backends_started() -> bool:
  """Whether JAX has already created its backends (XLA_FLAGS are read only at that moment)."""
  from jax._src import xla_bridge
  return bool(xla_bridge.backends_are_initialized())


def request_deterministic_gpu() -> bool:
  """Adds ``--xla_gpu_deterministic_ops=true`` to XLA_FLAGS if JAX has not started yet.

  Returns True when the flag is (now) in XLA_FLAGS before the backends start; False, with a
  warning, when the backends had already started without it (the call came too late).
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_gpu_deterministic_ops" in flags:
    return True
  if backends_started():
    logging.warning("JAX backends already started without %s: GPU results may vary run to run",
                    DETERMINISTIC_FLAG)
    return False
  os.environ["XLA_FLAGS"] = (flags + " " + DETERMINISTIC_FLAG).strip()
  return True
