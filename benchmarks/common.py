"""Shared helpers of the benchmarks: flags, environment header, interleaved timing, tables, JSON.

Timing protocol: every variant is called ``warmup`` times first (the first call
compiles; MJX code may recompile on the second), then ``repeats`` rounds run every variant once
per round, in an order rotated each round, so drift (clocks, thermals, other tenants) hits all
variants alike. Every call ends in ``jax.block_until_ready``. A jitted variant whose compile
cache grows during the timed rounds is reported as having recompiled (its times are suspect).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from typing import Any, Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

REFERENCE_DOWN_DIMS = (256, 512, 1024)


# --- flags -----------------------------------------------------------------------------------------

def int_list(text: str) -> tuple[int, ...]:
  """'1,28,256' -> (1, 28, 256); an empty string gives ()."""
  return tuple(int(t) for t in text.split(",") if t.strip())


def bool_flag(text: str) -> bool:
  """'true'/'1'/'yes' -> True, 'false'/'0'/'no' -> False; anything else is an error."""
  t = text.strip().lower()
  if t in ("true", "1", "yes"):
    return True
  if t in ("false", "0", "no"):
    return False
  raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def str_list(text: str) -> tuple[str, ...]:
  """'a,b' -> ('a', 'b')."""
  return tuple(t.strip() for t in text.split(",") if t.strip())


def add_timing_flags(parser: argparse.ArgumentParser, name: str, *, max_group_s: float) -> None:
  """Flags every benchmark shares: repeats, warm-up calls, time cap, precision, output path."""
  parser.add_argument("--repeats", type=int, default=5, help="timed rounds per group of variants")
  parser.add_argument("--warmup", type=int, default=2,
                      help="untimed calls per variant before timing (1st compiles; MJX may recompile on the 2nd)")
  parser.add_argument("--max_group_s", type=float, default=max_group_s,
                      help="cap in seconds on the timed rounds of one group: no round starts that would "
                           "end past it (at least 1 runs; fewer rounds are printed). 0 = no cap")
  parser.add_argument("--matmul_precision", default="default", choices=("default", "high", "highest"),
                      help="jax_default_matmul_precision for float32 (on GPU 'default' allows TF32)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", default=os.path.join("benchmarks", "results", f"{name}.json"),
                      help="JSON output path (folders are created)")


def add_network_flags(parser: argparse.ArgumentParser) -> None:
  """Sizes of the ConditionalUnet1D; the defaults are the reference network (65,878,279 params)."""
  parser.add_argument("--down_dims", type=int_list, default=REFERENCE_DOWN_DIMS, help="U-Net channels per level")
  parser.add_argument("--step_embed_dim", type=int, default=256, help="diffusion step embedding size")
  parser.add_argument("--obs_dim", type=int, default=23)
  parser.add_argument("--act_dim", type=int, default=7)
  parser.add_argument("--obs_horizon", type=int, default=2, help="T_o")
  parser.add_argument("--pred_horizon", type=int, default=16, help="T_p")
  parser.add_argument("--diffusion_steps", type=int, default=100, help="training (= DDPM sampling) steps N")
  parser.add_argument("--conv_impl", default="im2col", choices=("im2col", "xla"))
  parser.add_argument("--guide_hidden", type=int_list, default=(256, 256), help="GuideClassifier widths")


# --- environment -----------------------------------------------------------------------------------

def environment() -> dict[str, Any]:
  """JAX version, backend and devices, as a JSON-able dict."""
  dev = jax.devices()[0]
  return {
      "jax": jax.__version__,
      "jaxlib": getattr(jax.lib, "__version__", None) or _jaxlib_version(),
      "backend": jax.default_backend(),
      "device_kind": dev.device_kind,
      "device_count": jax.device_count(),
      "matmul_precision": str(jax.config.jax_default_matmul_precision),
      "time": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
  }


def _jaxlib_version() -> str:
  import jaxlib
  return jaxlib.__version__


def setup(args: argparse.Namespace, title: str) -> dict[str, Any]:
  """Applies the precision flag, prints the header (JAX version, backend, device) and returns it."""
  if args.matmul_precision != "default":
    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
  env = environment()
  print(f"# {title}\n")
  print(f"jax {env['jax']} (jaxlib {env['jaxlib']}), backend {env['backend']}, "
        f"device {env['device_kind']} x{env['device_count']}, matmul precision {env['matmul_precision']}, "
        f"{env['time']}")
  print(f"flags: {vars(args)}\n", flush=True)
  return env


# --- timing ----------------------------------------------------------------------------------------

def timed_call(fn: Callable[[], Any]) -> float:
  """Seconds of one call of ``fn``, up to ``jax.block_until_ready`` of its result."""
  start = time.perf_counter()
  jax.block_until_ready(fn())
  return time.perf_counter() - start


def _cache_size(fn: Any) -> Optional[int]:
  size = getattr(fn, "_cache_size", None)
  return size() if callable(size) else None


class Variant:
  """A named zero-argument callable to time, with the jitted function whose cache to watch."""

  def __init__(self, name: str, call: Callable[[], Any], jitted: Any = None):
    self.name, self.call, self.jitted = name, call, jitted


def warm_up(variants: Sequence[Variant], calls: int) -> dict[str, list[float]]:
  """Runs every variant ``calls`` times (at least once); returns the seconds of each call."""
  out = {}
  for v in variants:
    out[v.name] = [timed_call(v.call) for _ in range(max(1, calls))]
    print(f"  warm-up {v.name}: " + ", ".join(f"{t:.2f}" for t in out[v.name]) + " s", flush=True)
  return out


def time_interleaved(variants: Sequence[Variant], repeats: int,
                     max_s: float = 0.0) -> tuple[dict[str, list[float]], list[str], str]:
  """Times up to ``repeats`` rounds, each calling every variant once in a rotated order.

  A new round starts only if the rounds so far plus one more (at the slowest round's duration)
  fit in ``max_s`` seconds (0 = no cap); at least one round always runs.

  Returns:
    seconds per variant name (one entry per round), the names of jitted variants that
    recompiled during the rounds, and a note when fewer than ``repeats`` rounds ran.
  """
  times = {v.name: [] for v in variants}
  before = {v.name: _cache_size(v.jitted) for v in variants}
  n = len(variants)
  start, slowest, rounds = time.perf_counter(), 0.0, 0
  for r in range(repeats):
    elapsed = time.perf_counter() - start
    if r > 0 and max_s > 0 and elapsed + slowest > max_s:
      break
    round_start = time.perf_counter()
    for i in range(n):
      v = variants[(i + r) % n]
      times[v.name].append(timed_call(v.call))
      print(f"  round {r + 1} {v.name}: {times[v.name][-1]:.3f} s", flush=True)  # survives a kill
    slowest = max(slowest, time.perf_counter() - round_start)
    rounds += 1
  recompiled = [v.name for v in variants
                if before[v.name] is not None and _cache_size(v.jitted) != before[v.name]]
  note = ""
  if rounds < repeats:
    note = (f"{rounds} of {repeats} rounds ran: one round takes ~{slowest:.1f} s and --max_group_s={max_s:g}")
  return times, recompiled, note


def run_group(variants: Sequence[Variant], args: argparse.Namespace, *, warmup: Optional[int] = None,
              label: str = "") -> dict[str, Any]:
  """Warm-up, then interleaved timing of one group within ``args.max_group_s``; prints notes.

  Returns:
    JSON-able dict: warmup_s and times_s (seconds per call, by variant), stats, rounds, note,
    recompiled.
  """
  warm = warm_up(variants, args.warmup if warmup is None else warmup)
  times, recompiled, note = time_interleaved(variants, args.repeats, args.max_group_s)
  where = f" ({label})" if label else ""
  if note:
    print(f"note{where}: {note}", flush=True)
  if recompiled:
    print(f"WARNING{where}: recompiled while timing: {recompiled}", flush=True)
  return {"warmup_s": warm, "times_s": times, "stats": {k: stats(t) for k, t in times.items()},
          "rounds": len(next(iter(times.values()))), "note": note, "recompiled": recompiled}


def stats(times: Sequence[float]) -> dict[str, float]:
  """Median, min, max and interquartile range of a list of seconds."""
  a = np.asarray(times, np.float64)
  q25, q75 = np.percentile(a, [25, 75])
  return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max()),
          "q25": float(q25), "q75": float(q75), "n": int(a.size)}


def ratio_stats(num: Sequence[float], den: Sequence[float]) -> dict[str, float]:
  """Ratio of medians, and median / min / max of the per-round ratios (paired by round)."""
  per_round = [a / b for a, b in zip(num, den)]
  return {"of_medians": statistics.median(num) / statistics.median(den),
          "median": statistics.median(per_round), "min": min(per_round), "max": max(per_round)}


# --- memory ----------------------------------------------------------------------------------------

def peak_bytes() -> Optional[int]:
  """Peak bytes the allocator of device 0 has held in this process so far (GPU/TPU), else None."""
  try:
    ms = jax.devices()[0].memory_stats()
  except Exception:  # some backends raise instead of returning None
    return None
  return int(ms["peak_bytes_in_use"]) if ms and "peak_bytes_in_use" in ms else None


def compiled_bytes(jitted: Any, *args, **kwargs) -> Optional[dict[str, int]]:
  """XLA's memory analysis of ``jitted`` at these arguments (the compile is cached), or None."""
  try:
    ma = jitted.lower(*args, **kwargs).compile().memory_analysis()
  except Exception:
    return None
  if ma is None:
    return None
  out = {k: int(getattr(ma, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp", "alias")}
  out["total"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
  return out


# --- formatting and output -----------------------------------------------------------------------

def fmt_s(s: Optional[float]) -> str:
  if s is None or not math.isfinite(s):
    return "-"
  if s < 1e-3:
    return f"{s * 1e6:.0f} us"
  if s < 1:
    return f"{s * 1e3:.2f} ms"
  return f"{s:.3f} s"


def fmt_spread(st: Mapping[str, float]) -> str:
  """'median [min, max]' of a stats dict, in seconds."""
  return f"{fmt_s(st['median'])} [{fmt_s(st['min'])}, {fmt_s(st['max'])}]"


def fmt_rate(x: float) -> str:
  if x >= 1e6:
    return f"{x / 1e6:.2f}M"
  if x >= 1e4:
    return f"{x / 1e3:.1f}k"
  return f"{x:.1f}" if x < 100 else f"{x:.0f}"


def fmt_bytes(b: Optional[int]) -> str:
  if b is None:
    return "n/a"
  return f"{b / 2 ** 30:.2f} GiB" if b >= 2 ** 30 else f"{b / 2 ** 20:.1f} MiB"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
  """A GitHub markdown table."""
  lines = ["| " + " | ".join(map(str, headers)) + " |", "| " + " | ".join("---" for _ in headers) + " |"]
  lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
  return "\n".join(lines)


def group_notes(groups: Mapping[str, Any], prefix: str = "") -> list[str]:
  """Markdown lines ("", "Notes: ...") for the groups that ran short or recompiled; [] if none."""
  notes = []
  for b, g in groups.items():
    if isinstance(g, dict) and g.get("note"):
      notes.append(f"{prefix}batch {b}: {g['note']}")
    if isinstance(g, dict) and g.get("recompiled"):
      notes.append(f"{prefix}batch {b}: recompiled while timing {g['recompiled']}")
  return ["", "Notes: " + "; ".join(notes)] if notes else []


def finish(path: str, result: Any, text: str) -> Any:
  """The epilogue of every benchmark: prints the report text, writes the JSON, says where."""
  print(text)
  write_json(path, result)
  print(f"\nwrote {path}")
  return result


def main_of(parse_args: Callable, run: Callable) -> Callable:
  """``main(argv=None)`` of a benchmark module: ``run(parse_args(argv))``."""
  def main(argv=None):
    run(parse_args(argv))
  return main


def write_json(path: str, obj: Any) -> None:
  """Writes ``obj`` as indented JSON (numpy scalars converted), creating folders; atomic rename."""
  from ppguide_jax.checkpoint import save_text
  save_text(path, json.dumps(obj, indent=1, default=_json_default))


def _json_default(x):
  if isinstance(x, (np.integer,)):
    return int(x)
  if isinstance(x, (np.floating,)):
    return float(x)
  if isinstance(x, (np.ndarray, jax.Array)):
    return np.asarray(x).tolist()
  return str(x)


def param_count(params: Any) -> int:
  """Number of scalars in a parameter pytree."""
  return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def random_cond(key: jax.Array, batch: int, cond_dim: int) -> jax.Array:
  """(batch, cond_dim) standard-normal stand-in for normalised observations."""
  return jax.random.normal(key, (batch, cond_dim), jnp.float32)


def open_trained_workdir(workdir: str):
  """(config, Workdir) of a sweep whose policy stage is finished; SystemExit naming the problem otherwise."""
  from ppguide_jax import checkpoint
  from ppguide_jax.pipeline import api
  try:
    cfg, wd = api.open_workdir(workdir)
  except checkpoint.CheckpointError as e:
    raise SystemExit(f"--workdir: {e}") from e
  if wd.record("policy") is None:
    raise SystemExit(f"--workdir={workdir}: the policy stage is not finished for its config.json")
  return cfg, wd
