"""Errors a person can act on: one line naming the problem and the fix, the traceback on request.

``run_app(main)`` runs an absl main under ``guard``, with flag-parsing errors (a wrong type, a
missing required flag, a config file or preset that cannot load) as one line too.
``guard(main)`` wraps a command-line main (``experiments/sweep.py``): a ``PipelineError`` prints
its message, Ctrl-C prints how to resume (exit 130), an unknown ``--config.<field>`` override names
the field's dotted path and the closest existing name, any other exception prints its type and
message; the traceback comes only with ``--traceback`` or ``--verbosity`` >= 1.
"""
from __future__ import annotations

import difflib
import importlib.util
import os
import signal
import sys
import traceback
from typing import Callable, NoReturn, Sequence

import ml_collections

INTERRUPTED = "interrupted: rerun the same command to resume (finished stages are kept)"


class PipelineError(Exception):
  """An error whose message (one line) names the problem and what to do about it."""


class _Terminated(BaseException):
  pass


def guard(main: Callable[[], object], argv: Sequence[str] | None = None) -> NoReturn:
  """Runs ``main()`` and exits: 0, 1 on an error (one line on stderr), 130 on Ctrl-C, 143 on SIGTERM."""
  argv = list(sys.argv if argv is None else argv)

  def terminate(signum, frame):
    raise _Terminated()
  signal.signal(signal.SIGTERM, terminate)  # a `kill` unwinds like Ctrl-C: partial times are kept
  try:
    main()
  except SystemExit:
    raise
  except (KeyboardInterrupt, _Terminated) as e:
    _close_progress_bars()
    if wants_traceback(argv):
      traceback.print_exc()
    terminated = isinstance(e, _Terminated)
    print(INTERRUPTED.replace("interrupted", "terminated") if terminated else INTERRUPTED, file=sys.stderr, flush=True)
    sys.stdout.flush()
    # Exit without the interpreter's teardown: an interrupt can land while XLA's or a checkpoint
    # writer's threads are busy, and tearing the runtime down under them has crashed the process
    # (SIGSEGV instead of 130). What is finished is on disk already (every stage writes atomically).
    os._exit(143 if terminated else 130)
  except Exception as e:  # pylint: disable=broad-except
    _close_progress_bars()
    if wants_traceback(argv):
      traceback.print_exc()
    print(f"error: {describe(e, argv)}", file=sys.stderr, flush=True)
    sys.exit(1)
  sys.exit(0)


def parse_flags(argv: Sequence[str]) -> list[str]:
  """absl's flag parsing, raising a one-line ``PipelineError`` where absl would print and exit."""
  from absl import flags
  try:
    return flags.FLAGS(list(argv))
  except flags.Error as e:
    raise PipelineError(flag_error_line(str(e))) from None


def flag_error_line(message: str) -> str:
  """absl's flag error (a config file's traceback included) -> one line with what to do."""
  lines = [l.strip() for l in message.strip().splitlines() if l.strip()]
  head = lines[0] if lines else message
  if "Error whilst parsing config file" in head and len(lines) > 1:
    # config_flags embeds the file's traceback: keep the flag and the exception's own message.
    head = head.split(": Error whilst parsing config file")[0] + ": " + lines[-1].split(": ", 1)[-1]
  return f"{head} (--helpshort lists the flags)"


def run_app(main: Callable[[list[str]], object]) -> NoReturn:
  """``app.run(main)`` under ``guard``, flag errors as one line (the command-line entry point)."""
  from absl import app
  guard(lambda: app.run(main, flags_parser=parse_flags))


def _close_progress_bars() -> None:
  # A bar left open would put the error on its line.
  from tqdm import tqdm
  for bar in list(getattr(tqdm, "_instances", ())):
    bar.close()


def wants_traceback(argv: Sequence[str]) -> bool:
  """--traceback, or --verbosity (-v) >= 1, read from argv (the flags may not have parsed)."""
  for i, a in enumerate(argv):
    if a in ("--traceback", "--traceback=true", "--traceback=True", "--traceback=1"):
      return True
    for name in ("--verbosity", "-v"):
      value = a[len(name) + 1:] if a.startswith(name + "=") else (
          argv[i + 1] if a == name and i + 1 < len(argv) else None)
      if value is not None:
        try:
          if int(value) >= 1:
            return True
        except ValueError:
          pass
  return False


def describe(e: BaseException, argv: Sequence[str] = ()) -> str:
  """The one line printed for ``e``."""
  if isinstance(e, PipelineError):
    return str(e)
  missing = missing_config_file(argv)
  if missing:
    return missing
  if isinstance(e, (AttributeError, KeyError)):
    unknown = unknown_override(argv)
    if unknown:
      return unknown
  msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
  if isinstance(e, ValueError) and msg.startswith("config."):  # config.validate_config names the field
    return f"{msg} (fix the config file or its --{msg.split(':')[0]}=... override)"
  return f"{type(e).__name__}: {msg} (rerun with --traceback to see where)"


def unknown_override(argv: Sequence[str]) -> str | None:
  """The line for the first ``--config.<path>=`` override that names no field of the config file."""
  config_arg = next((a.split("=", 1)[1] for a in argv if a.startswith("--config=")), None)
  overrides = [a[len("--config."):].split("=", 1)[0] for a in argv if a.startswith("--config.")]
  if config_arg is None or not overrides:
    return None
  try:
    cfg = load_config_file(config_arg)
  except Exception:  # pylint: disable=broad-except
    return None
  for path in overrides:
    node, parts = cfg, path.split(".")
    for depth, part in enumerate(parts):
      if not isinstance(node, ml_collections.ConfigDict):
        break
      if part not in node:
        keys = sorted(node.keys())
        prefix = ".".join(parts[:depth])
        close = difflib.get_close_matches(part, keys, n=1, cutoff=0.5)
        where = f"config.{prefix}" if prefix else "config"
        hint = (f"did you mean config.{prefix + '.' if prefix else ''}{close[0]}?" if close
                else f"{where} has {', '.join(keys)}")
        return f"unknown config field config.{path} (from --config.{path}=...): {hint}"
      node = node[part]
  return None


def missing_config_file(argv: Sequence[str]) -> str | None:
  """The line for a ``--config=<file>[:preset]`` whose file does not exist."""
  arg = next((a.split("=", 1)[1] for a in argv if a.startswith("--config=")), None)
  if arg is None:
    return None
  path = arg.partition(":")[0]
  if os.path.isfile(path):
    return None
  folder = os.path.dirname(path) or "."
  there = sorted(f for f in os.listdir(folder) if f.endswith(".py")) if os.path.isdir(folder) else []
  close = difflib.get_close_matches(os.path.basename(path), there, n=1)
  hint = f"did you mean {os.path.join(folder, close[0])}?" if close else (
      f"{folder} has {', '.join(there)}" if there else "give a configs/<task>.py file")
  return f"--config {arg}: no such file {path}: {hint}"


def load_config_file(arg: str) -> ml_collections.ConfigDict:
  """``configs/<task>.py[:preset]`` -> its ``get_config(preset)``, as config_flags loads it."""
  path, _, preset = arg.partition(":")
  spec = importlib.util.spec_from_file_location("_ppguide_config_file", os.path.abspath(path))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(preset) if preset else mod.get_config()
