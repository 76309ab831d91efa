"""The runner: runs (or resumes) the stages of stages.STAGE_TABLE in a locked work directory.

It says what it does while it works: a line when a stage starts (``stage i/N [name] what it does,
its size``), progress bars in episodes for the evaluation, a line when a stage ends with its time
(summed over every process that worked on it, also in stage.json and the report) and a table at
the end. Everything that can reject the config runs before anything is written; a finished stage
whose files no longer match the checksums in its stage.json re-runs (or, for the policy's
training, the run stops and says what to delete).
"""
from __future__ import annotations

import contextlib
import errno
import math
import os
import shutil
import socket
import time

import jax
import ml_collections

from ppguide_jax import checkpoint
from ppguide_jax import config as config_lib
from ppguide_jax import runtime
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.evaluate import get_method, method_episodes
from ppguide_jax.pipeline.adapters import log, make_task_env, policy_config
from ppguide_jax.pipeline.errors import PipelineError
from ppguide_jax.pipeline.stages import STAGE_TABLE, STAGES, Context, Stage
from ppguide_jax.pipeline.workdir import Workdir, fingerprints, save_config
from ppguide_jax.sections import FieldNameError, RunConfig

# Reference U-Net, DDPM 100 steps, batch 28, on 2 CPU cores (benchmarks/RESULTS.md, "CPU reference").
_CPU_CHUNKS_PER_S = 1.9
_H100_CHUNKS_PER_S = 2982.0  # the same sampler at batch >= 1024 on one H100 (docs/architecture.md)
_GPU_PRESETS = ("full", "hetero")


def run(cfg: ml_collections.ConfigDict, workdir: str, until: str | None = None,
        eval_order: tuple[str, ...] = ()) -> dict:
  """Runs (or resumes) the pipeline; returns the stage timings and the stage folders.

  ``until`` names the last stage to run (e.g. "classifiers" for a probe of the guidance); None
  runs all of STAGES and writes the report. ``eval_order`` names methods of ``eval.methods`` the
  evaluation runs first, in that order (for a run that a time limit may cut: the methods wanted
  most finish first); it changes no number and no fingerprint. Raises PipelineError (one line: the problem and the
  fix) for a work directory that cannot be used: a regular file, or one another process holds.
  """
  if until is not None and until not in STAGES:
    raise ValueError(f"until must be one of {STAGES}, got {until!r}")
  root = _check_workdir_path(workdir)
  # Everything that can reject the config, before the work directory is touched.
  try:
    typed = config_lib.validate_config(cfg)  # what the stages read, built once
  except FieldNameError as e:  # a field no section has (or a partial config): named, one line
    raise PipelineError(f"{e}; fix the config file or its --config.<section>.<field>=... override") from e
  eval_order = tuple(eval_order)
  for m in eval_order:
    if m not in tuple(cfg.eval.methods):
      raise PipelineError(f"--eval_order: {m!r} is not one of eval.methods {tuple(cfg.eval.methods)}")
  if len(set(eval_order)) != len(eval_order):
    raise PipelineError(f"--eval_order names a method twice: {eval_order}")
  env = _build("env", lambda: make_task_env(typed))
  policy = _build("policy", lambda: DiffusionPolicy(policy_config(typed, env)))
  plan = _plan(typed, until)
  warning = gpu_preset_on_cpu_warning(typed, env)
  if warning:
    log(warning)
  wd = Workdir(root, fingerprints(cfg))
  with contextlib.ExitStack() as held:
    try:
      held.enter_context(wd.lock())
    except OSError as e:  # a read-only work directory (its .lock cannot be created)
      if e.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
        raise
      return _read_only(wd, plan, e)
    _enable_compilation_cache(root)
    runtime.track_compiles()
    save_config(wd.root, cfg)
    d, timings = _run_plan(wd, plan, Context(cfg=typed, env=env, policy=policy, root=wd.root, dirs={},
                                             timings={}, eval_order=eval_order))
  if "report" in d:
    log(f"report: {os.path.join(d['report'], 'report.md')}")
  else:
    log(f"stopped after '{until}' (--until); rerun without it to finish")
  return {"timings": timings, "dirs": d}


def partial_report(cfg: ml_collections.ConfigDict, workdir: str) -> str:
  """Writes ``<workdir>/report_partial/`` from what is finished, running nothing; returns its path.

  For a sweep cut short (e.g. by a batch scheduler's time limit): the finished stages and the methods the
  evaluation has finished so far (its partial folder, if begun with the current config). The
  report lists the methods still missing (all of them if only the branch diagnostics are done).
  Raises PipelineError if neither the branches stage nor any method of the evaluation is finished.
  The real report stage is untouched: rerunning the sweep resumes and writes it.
  """
  from ppguide_jax import report as report_lib
  root = _check_workdir_path(workdir)
  typed = config_lib.validate_config(cfg)
  wd = Workdir(root, fingerprints(cfg))
  dirs: dict[str, str] = {}
  timings: dict[str, float] = {}
  for stage in _plan(typed, None):
    if stage.name in ("report", "videos"):
      continue
    rec = wd.record(stage.name)
    if rec is not None:
      dirs[stage.name], timings[stage.name] = wd.done_dir(stage.name), rec["wall_s"]
    elif stage.name == "evaluation" and wd.partial_is_current("evaluation"):
      dirs["evaluation"] = wd.partial_dir("evaluation")
      timings["evaluation"] = sum(r["wall_s"] for r in wd.earlier_runs("evaluation"))
  ev = dirs.get("evaluation")
  evaluated = ev is not None and any(os.path.exists(os.path.join(ev, f"{m}.npz")) for m in cfg.eval.methods)
  if not evaluated and "branches" not in dirs:
    raise PipelineError(f"nothing to report in {workdir} for this config yet: run the sweep (it resumes) until the "
                        f"branches stage or the first evaluated method has finished")
  out = os.path.join(root, "report_partial")
  tmp = out + ".tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  os.makedirs(tmp)
  report_lib.write_report(typed, root, dirs, timings, tmp)
  shutil.rmtree(out, ignore_errors=True)
  os.replace(tmp, out)
  log(f"partial report: {os.path.join(out, 'report.md')}")
  return out


def _build(section: str, make):
  try:
    return make()
  except (ValueError, TypeError) as e:  # the library's checks name the field, not the config path
    raise PipelineError(f"config.{section}: {e} (fix the config file or its --config.{section}.<field>=... "
                        f"override)") from e


def _plan(cfg: RunConfig, until: str | None) -> list[Stage]:
  plan = []
  for stage in STAGE_TABLE:
    if stage.runs_for(cfg):
      plan.append(stage)
    if stage.name == until:
      break
  return plan


def _run_plan(wd: Workdir, plan: list[Stage], ctx: Context) -> tuple[dict, dict]:
  """Runs or finds every stage of ``plan`` (the lock held); prints the stage times."""
  start = time.time()
  for i, stage in enumerate(plan, 1):
    ctx.dirs[stage.name] = _run_stage(wd, stage, ctx, i, len(plan))
  log("summary (stage times summed over every run that worked on them):")
  for stage in ctx.dirs:
    rec = wd.record(stage) or {}
    log(f"  {stage:<12} {ctx.timings[stage]:8.1f} s  {_short(rec.get('summary', {}))}")
  log(f"  {'total':<12} {sum(ctx.timings.values()):8.1f} s  (this process: {time.time() - start:.1f} s)")
  return ctx.dirs, ctx.timings


def _read_only(wd: Workdir, plan: list[Stage], error: OSError) -> dict:
  """A work directory that cannot be written: fine when every stage of the plan is finished with
  this config and its files are intact (nothing to run; the report is where it was); else the
  one-line error naming the first stage left and the fix."""
  for stage in plan:
    rec = wd.record(stage.name)
    if rec is None or wd.changed_files(stage.name, rec):
      raise PipelineError(f"work directory {wd.root} is not writable ({error.strerror}) and stage '{stage.name}' "
                          f"is not finished with this config: copy it to a writable place (cp -r {wd.root} NEW) "
                          f"and run with --workdir=NEW") from None
  d = {stage.name: wd.done_dir(stage.name) for stage in plan}
  timings = {stage.name: wd.record(stage.name)["wall_s"] for stage in plan}
  log(f"work directory {wd.root} is read-only; every stage is finished with this config, nothing to run")
  if "report" in d:
    log(f"report: {os.path.join(d['report'], 'report.md')}")
  return {"timings": timings, "dirs": d}


def _check_workdir_path(workdir: str) -> str:
  root = os.path.abspath(workdir)
  if os.path.exists(root) and not os.path.isdir(root):
    raise PipelineError(f"--workdir {workdir} is a file, not a directory: give a folder path (it is created if "
                        f"missing)")
  parent = root
  while not os.path.exists(parent):
    parent = os.path.dirname(parent)
  if not os.path.isdir(parent):
    raise PipelineError(f"--workdir {workdir}: {parent} is a file, not a directory: give a folder path")
  return root


def _run_stage(wd: Workdir, stage: Stage, ctx: Context, i: int, n: int) -> str:
  name = stage.name
  rec = wd.record(name)
  if rec is not None:
    changed = wd.changed_files(name, rec)
    why = None if changed or stage.stale is None else stage.stale(ctx, wd.done_dir(name), rec)
    if why:
      log(f"[{name}] {why}: re-running it")
    elif not changed:
      ctx.timings[name] = rec["wall_s"]
      runs = len(rec.get("runs", ())) or 1
      log(f"stage {i}/{n} [{name}] cached ({rec['wall_s']:.1f} s when run{f', {runs} runs' if runs > 1 else ''})"
          f"{'' if 'files' in rec else ' (not verified: written before checksums)'}: {_short(rec['summary'])}")
      return wd.done_dir(name)
    else:
      listed = ", ".join(changed[:3]) + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
      if not stage.rerun_if_changed:
        raise PipelineError(f"stage '{name}': {len(changed)} file(s) changed since it finished ({listed}): delete "
                            f"{wd.done_dir(name)} and rerun the same command to redo the stage")
      if stage.redo_changed_only:
        log(f"[{name}] {len(changed)} file(s) changed since the stage finished ({listed}): redoing only those")
        wd.reopen(name, rec, changed)
      else:
        log(f"[{name}] {len(changed)} file(s) changed since the stage finished ({listed}): re-running it")
  log(f"stage {i}/{n} [{name}] {stage.about(ctx.cfg, ctx.env) if stage.about else ''}".rstrip())
  part = wd.begin(name)
  runs = wd.earlier_runs(name)
  if runs:
    log(f"[{name}] resuming after {len(runs)} interrupted run(s) ({sum(r['wall_s'] for r in runs):.1f} s so far)")
  start, compiled = time.time(), runtime.compile_totals()
  try:
    summary = stage.fn(ctx, part)
  except BaseException as e:
    if os.path.isdir(part):
      wd.save_runs(name, runs + [_this_run(time.time() - start, compiled)])
    if isinstance(e, _READ_ERRORS):
      unreadable = _unreadable_file(wd, name, e)
      if unreadable is not None:
        raise unreadable from e
    raise
  wall = time.time() - start
  runs = runs + [_this_run(wall, compiled)]
  total = sum(r["wall_s"] for r in runs)
  wd.commit(name, total, summary, runs)
  ctx.ran.add(name)
  ctx.timings[name] = total
  over = f" ({total:.1f} s over {len(runs)} runs)" if len(runs) > 1 else ""
  log(f"[{name}] done in {wall:.1f} s{over}, of which {runtime.describe_compiles(runs[-1]['compile'])}: "
      f"{_short(summary)}")
  return wd.done_dir(name)


# What the readers of stage files raise for a missing, truncated or corrupt file (naming it).
_READ_ERRORS = (checkpoint.CheckpointError, ValueError, FileNotFoundError, EOFError)


def _this_run(wall_s: float, compiled: dict) -> dict:
  """One process's run of a stage: its wall time, where it ran, and what it compiled (``runtime.
  compile_since(compiled)``: programs, cache hits, seconds tracing, lowering and compiling)."""
  return {"wall_s": wall_s, "pid": os.getpid(), "host": socket.gethostname(), "backend": jax.default_backend(),
          "device": jax.devices()[0].device_kind, "ended": time.strftime("%Y-%m-%d %H:%M:%S"),
          "compile": runtime.compile_since(compiled)}


def _unreadable_file(wd: Workdir, stage: str, e: Exception) -> PipelineError | None:
  """The one-line error for a stage that cannot read a file of a finished stage (or its own partial one)."""
  msg = str(e).splitlines()[0] if str(e) else type(e).__name__
  short = msg if len(msg) <= 200 else msg[:197] + "..."
  for owner in STAGES:
    for folder, what in ((wd.done_dir(owner), f"the finished stage '{owner}'"),
                         (wd.partial_dir(owner), f"the unfinished stage '{owner}'")):
      if folder + os.sep in msg:
        return PipelineError(f"stage '{stage}' cannot read a file of {what} ({short}): delete {folder} and rerun "
                             f"the same command to redo that stage")
  return None


def gpu_preset_on_cpu_warning(cfg, env) -> str | None:
  """A warning, with a lower bound on the time, when a GPU-sized preset runs on a CPU backend."""
  preset = cfg.preset
  if preset not in _GPU_PRESETS or jax.default_backend() != "cpu":
    return None
  calls = math.ceil(env.episode_length / cfg.policy.action_horizon)
  episodes = len(tuple(cfg.rollouts.epochs)) * cfg.rollouts.episodes_per_checkpoint
  episodes += sum(method_episodes(cfg, get_method(m)) for m in cfg.eval.methods)
  steps = cfg.policy.num_inference_steps or cfg.policy.num_train_steps
  chunks = episodes * calls * steps / 100  # in 100-step reference chunks
  hours, gpu_min = chunks / _CPU_CHUNKS_PER_S / 3600, chunks / _H100_CHUNKS_PER_S / 60
  return (f"warning: the '{preset}' preset is sized for one GPU, but JAX runs on the CPU here: the policy calls of "
          f"its {episodes:,} episodes alone take at least ~{hours:,.0f} h on 2 CPU cores "
          f"({_CPU_CHUNKS_PER_S} chunks/s; ~{gpu_min:.0f} min on one H100); for a CPU run use the 'smoke' preset "
          f"(--config=configs/{cfg.task}.py:smoke)")


def _short(summary: dict) -> str:
  """One line: scalars as k=v (floats to 4 significant digits), dicts one level deep, no lists."""
  def fmt(v):
    if isinstance(v, float):
      return f"{v:.4g}"
    if isinstance(v, dict):
      inner = [f"{k}: {fmt(x)}" for k, x in v.items() if not isinstance(x, (list, dict))]
      inner += [f"{k}: {'/'.join(fmt(y) for y in x)}" for k, x in v.items()
                if isinstance(x, list) and len(x) <= 4]
      return "{" + ", ".join(inner) + "}"
    return str(v)
  return ", ".join(f"{k}={fmt(v)}" for k, v in summary.items() if not isinstance(v, list))


def _enable_compilation_cache(workdir: str) -> None:
  # Reruns (resume after a kill, a changed late-stage field) then skip XLA compilation.
  cache = os.environ.get("PPGUIDE_JAX_CACHE", os.path.join(os.path.abspath(workdir), ".jax_cache"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
