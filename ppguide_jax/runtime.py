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


# XLA compilations of this process, from jax.monitoring's events: the programs compiled (or taken
# from the persistent compilation cache: that is inside the backend-compile event too) and the
# seconds of tracing, lowering and compiling. A stage's runs record the difference over the stage.
_COMPILE_DURATIONS = {"/jax/core/compile/backend_compile_duration": ("compiles", "compile_s"),
                      "/jax/core/compile/jaxpr_trace_duration": (None, "trace_s"),
                      "/jax/core/compile/jaxpr_to_mlir_module_duration": (None, "lower_s")}
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_totals = {"compiles": 0, "compile_s": 0.0, "trace_s": 0.0, "lower_s": 0.0, "cache_hits": 0}
_tracking = False


def _on_duration(event: str, duration: float, **_) -> None:
  count, seconds = _COMPILE_DURATIONS.get(event, (None, None))
  if seconds is not None:
    _totals[seconds] += float(duration)
  if count is not None:
    _totals[count] += 1


def _on_event(event: str, **_) -> None:
  if event == _CACHE_HIT:
    _totals["cache_hits"] += 1


def track_compiles() -> None:
  """Starts counting this process's compilations (idempotent; read with ``compile_totals``)."""
  global _tracking
  if not _tracking:
    import jax
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)
    _tracking = True


def compile_totals() -> dict:
  """{compiles, compile_s, trace_s, lower_s, cache_hits} since ``track_compiles`` (a copy)."""
  return dict(_totals)


def compile_since(before: dict) -> dict:
  """``compile_totals()`` minus ``before`` (seconds rounded to 0.1 ms)."""
  now = compile_totals()
  return {k: (round(now[k] - before[k], 4) if isinstance(now[k], float) else now[k] - before[k]) for k in now}


def describe_compiles(c: dict) -> str:
  """'X.X s compiling (N programs, H from the compilation cache)' of a ``compile_since`` dict."""
  return (f"{c['compile_s'] + c['trace_s'] + c['lower_s']:.1f} s compiling ({c['compiles']} programs, "
          f"{c['cache_hits']} from the compilation cache)")
