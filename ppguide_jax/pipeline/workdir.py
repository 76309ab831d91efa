"""The stages' fingerprints and the work directory's stage folders (the table: ``stages.py``).

A stage works in ``<workdir>/<stage>.partial/`` and, when complete, renames that folder to
``<workdir>/<stage>/`` with a ``stage.json`` holding its fingerprint, its wall time (summed over
the processes that worked on it: an interrupted one leaves its time in ``runs.json`` of the
partial folder), a summary and the size and sha256 of every file it wrote (a rerun checks them).
A process working in the directory holds ``<workdir>/.lock`` (``WorkdirLock``).

Fingerprints. The stages of the legacy chain (those that always run) form a chain: each hashes
``{"previous": fingerprint of the chain stage before it, "fields": the config fields it reads}``,
so a changed field re-runs its stage and every later one. An optional stage (``enabled`` set)
is off that chain: it hashes the chain stage before it and its own fields, and a later stage
mixes its fingerprint in (an ``"extra"`` key) only when that stage actually reads it for this
config. Config fields added after a work directory was written are listed in
``config.AS_BEFORE`` with the value that means "as before": an old config.json gets them at that
value when it is read (``config.migrate``), and at that value a field is left out of every hash, so
old work directories stay valid.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from typing import Any

import ml_collections

from ppguide_jax import checkpoint
from ppguide_jax import config as config_lib
from ppguide_jax.pipeline.stages import STAGE_BY_NAME, STAGE_TABLE, STAGES, Context, Stage  # noqa: F401 (re-exported)


def _canonical(value: Any) -> Any:
  if isinstance(value, ml_collections.ConfigDict):
    return {k: _canonical(value[k]) for k in sorted(value.keys())}
  if isinstance(value, (list, tuple)):
    return [_canonical(v) for v in value]
  return value


def _is_neutral(path: str, value: Any) -> bool:
  as_before = config_lib.AS_BEFORE
  return path in as_before and _canonical(value) == _canonical(as_before[path])


def _hashed(value: Any, path: str) -> Any:
  """``_canonical(value)`` without the fields of ``config.AS_BEFORE`` at their "as before" value."""
  if isinstance(value, ml_collections.ConfigDict):
    return {k: _hashed(value[k], f"{path}.{k}") for k in sorted(value.keys())
            if not _is_neutral(f"{path}.{k}", value[k])}
  return _canonical(value)


_ABSENT = object()


def _field(cfg: ml_collections.ConfigDict, name: str) -> Any:
  """``cfg[name]`` as hashed; "a.b" is a field of section a, "a.-b,c" section a without b, c.

  Returns _ABSENT for a field at its ``config.AS_BEFORE`` value. Every field must be there (a
  config.json that predates one is migrated when read).
  """
  if "." not in name:
    return _ABSENT if _is_neutral(name, cfg[name]) else _hashed(cfg[name], name)
  section, field = name.split(".", 1)
  if field.startswith("-"):
    dropped = set(field[1:].split(","))
    return {k: v for k, v in _hashed(cfg[section], section).items() if k not in dropped}
  path = f"{section}.{field}"
  value = cfg[section][field]
  return _ABSENT if _is_neutral(path, value) else _hashed(value, path)


def _key(name: str) -> str:
  """The name a field is hashed under: a drop list ("a.-b,c") without its ``config.AS_BEFORE``
  fields, so that dropping a new field from a section leaves the section's hash as it was (a list of
  new fields alone hashes under the section's own name)."""
  section, _, field = name.partition(".")
  if not field.startswith("-"):
    return name
  kept = [f for f in field[1:].split(",") if f"{section}.{f}" not in config_lib.AS_BEFORE]
  return f"{section}.-" + ",".join(kept) if kept else section  # nothing dropped but new fields: the section


def _hash(obj: dict) -> str:
  return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def fingerprints(cfg: ml_collections.ConfigDict) -> dict[str, str]:
  """Stage -> hash of the config fields it reads, chained through the stages before it.

  Only the stages that run for ``cfg`` have one (an optional stage that is off has none).
  """
  out, previous = {}, ""
  for stage in STAGE_TABLE:
    if not stage.runs_for(cfg):
      continue
    fields = {_key(f): v for f in stage.fields if (v := _field(cfg, f)) is not _ABSENT}
    blob = {"previous": previous, "fields": fields}
    extra = {r: out[r] for r in stage.reads_for(cfg) if STAGE_BY_NAME[r].enabled is not None and r in out}
    if extra:
      blob["extra"] = extra
    out[stage.name] = _hash(blob)
    if stage.enabled is None:
      previous = out[stage.name]
  return out


class Workdir:
  """Paths and completion markers of the stages."""

  def __init__(self, root: str, fps: dict[str, str]):
    self.root = os.path.abspath(root)
    self.fps = fps
    os.makedirs(self.root, exist_ok=True)

  def done_dir(self, stage: str) -> str:
    return os.path.join(self.root, stage)

  def partial_dir(self, stage: str) -> str:
    return os.path.join(self.root, stage + ".partial")

  def record(self, stage: str) -> dict | None:
    path = os.path.join(self.done_dir(stage), STAGE_FILE)
    if stage not in self.fps or not os.path.exists(path):
      return None
    try:
      with open(path) as f:
        rec = json.load(f)
    except (OSError, json.JSONDecodeError):
      return None
    return rec if rec.get("fingerprint") == self.fps[stage] else None

  def partial_is_current(self, stage: str) -> bool:
    """Whether the stage's partial folder (an interrupted run) was begun with the current fingerprint."""
    marker = os.path.join(self.partial_dir(stage), "fingerprint")
    if stage not in self.fps or not os.path.exists(marker):
      return False
    with open(marker) as f:
      return f.read().strip() == self.fps[stage]

  def current_dir(self, stage: str) -> str | None:
    """The stage's folder for the current config: the finished one, else the partial one (an
    interrupted run's work so far), each only when its fingerprint is current; else None."""
    if self.record(stage) is not None:
      return self.done_dir(stage)
    if self.partial_is_current(stage):
      return self.partial_dir(stage)
    return None

  def begin(self, stage: str) -> str:
    """The partial folder to work in; kept from an interrupted run of the same fingerprint."""
    part = self.partial_dir(stage)
    if os.path.isdir(part) and not self.partial_is_current(stage):
      shutil.rmtree(part)
    os.makedirs(part, exist_ok=True)
    with open(os.path.join(part, "fingerprint"), "w") as f:
      f.write(self.fps[stage])
    return part

  def earlier_runs(self, stage: str) -> list[dict]:
    """The runs (wall_s, pid, host, ...) of earlier processes that worked on the stage's current partial folder."""
    path = os.path.join(self.partial_dir(stage), RUNS_FILE)
    if not self.partial_is_current(stage) or not os.path.exists(path):
      return []
    try:
      with open(path) as f:
        return list(json.load(f))
    except (OSError, ValueError):
      return []

  def save_runs(self, stage: str, runs: list[dict]) -> None:
    """Keeps the runs so far in the partial folder (an interrupted stage's time counts when it finishes)."""
    checkpoint.save_text(os.path.join(self.partial_dir(stage), RUNS_FILE), json.dumps(runs))

  def commit(self, stage: str, wall_s: float, summary: dict, runs: list[dict] | None = None) -> None:
    """Finishes the stage: stage.json with its fingerprint, its wall time (the sum over ``runs``, the
    processes that worked on it, when given), its summary and the size and sha256 of every file in
    its folder; then renames the partial folder to the stage's."""
    part, done = self.partial_dir(stage), self.done_dir(stage)
    runs_path = os.path.join(part, RUNS_FILE)
    if os.path.exists(runs_path):
      os.remove(runs_path)
    rec = {"fingerprint": self.fps[stage], "wall_s": wall_s, "summary": summary}
    if runs is not None:
      rec["runs"] = runs
    rec["files"] = file_checksums(part)
    with open(os.path.join(part, STAGE_FILE), "w") as f:
      json.dump(rec, f, indent=1, default=float)
    if os.path.isdir(done):
      shutil.rmtree(done)
    os.replace(part, done)

  def reopen(self, stage: str, rec: dict, changed: list[str]) -> None:
    """Turns a finished stage back into its partial folder, without the ``changed`` files and its
    record but with its other files and its runs so far, for a stage that then redoes only what is
    missing (``Stage.redo_changed_only``)."""
    part, done = self.partial_dir(stage), self.done_dir(stage)
    if os.path.isdir(part):
      shutil.rmtree(part)
    os.replace(done, part)
    for rel in list(changed) + [STAGE_FILE]:
      path = os.path.join(part, rel)
      if os.path.isfile(path):
        os.remove(path)
    with open(os.path.join(part, "fingerprint"), "w") as f:
      f.write(self.fps[stage])
    self.save_runs(stage, list(rec.get("runs") or [{"wall_s": float(rec.get("wall_s", 0.0))}]))

  def changed_files(self, stage: str, rec: dict) -> list[str]:
    """The files of a finished stage that are missing or differ from the checksums in its record.

    A record without checksums (written before they existed) is not verified: [].
    """
    files = rec.get("files")
    if not files:
      return []
    done, bad = self.done_dir(stage), []
    for rel, (size, digest) in sorted(files.items()):
      path = os.path.join(done, rel)
      if not os.path.isfile(path) or os.path.getsize(path) != size or _sha256(path) != digest:
        bad.append(rel)
    return bad

  def lock(self) -> "WorkdirLock":
    """The work directory's lock (``<root>/.lock``): ``with wd.lock(): ...``."""
    return WorkdirLock(self.root)


STAGE_FILE = "stage.json"
RUNS_FILE = "runs.json"  # in a partial folder: the runs of the processes interrupted on it


def _sha256(path: str) -> str:
  with open(path, "rb") as f:
    return hashlib.file_digest(f, "sha256").hexdigest()


def file_checksums(folder: str) -> dict[str, list]:
  """relative path -> [size, sha256] of every file under ``folder`` except stage.json."""
  out = {}
  for dirpath, _, names in os.walk(folder):
    for name in names:
      path = os.path.join(dirpath, name)
      rel = os.path.relpath(path, folder)
      if rel != STAGE_FILE and os.path.isfile(path):
        out[rel] = [os.path.getsize(path), _sha256(path)]
  return out


class WorkdirLock:
  """An exclusive ``fcntl.flock`` on ``<root>/.lock``, holding the holder's pid, host and start time.

  The kernel drops the lock when the process exits, however it exits, so a killed run never
  leaves a stale lock; the file itself stays.
  """

  def __init__(self, root: str):
    self.path = os.path.join(root, ".lock")
    self._fd = None

  def __enter__(self) -> "WorkdirLock":
    import fcntl
    import socket

    fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
      holder = self.holder()
      os.close(fd)
      from ppguide_jax.pipeline.errors import PipelineError
      raise PipelineError(f"work directory {os.path.dirname(self.path)} is in use by {holder}: wait for it to "
                          f"finish (or stop it), or give another --workdir") from None
    os.ftruncate(fd, 0)
    info = {"pid": os.getpid(), "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime())}
    os.write(fd, json.dumps(info).encode())
    os.fsync(fd)
    self._fd = fd
    return self

  def holder(self) -> str:
    """Who holds the lock, in words (from the lock file)."""
    try:
      with open(self.path) as f:
        info = json.load(f)
      return f"process {info['pid']} on {info['host']} (started {info['started']})"
    except (OSError, ValueError, KeyError, TypeError):
      return "another process"

  def __exit__(self, *exc) -> None:
    import fcntl

    if self._fd is not None:
      fcntl.flock(self._fd, fcntl.LOCK_UN)
      os.close(self._fd)
      self._fd = None


def save_config(root: str, cfg: ml_collections.ConfigDict) -> None:
  """Writes ``<root>/config.json``, the config a sweep ran with (read back by ``open_workdir``)."""
  checkpoint.save_text(os.path.join(root, "config.json"), json.dumps(_canonical(cfg), indent=1, default=str))


def open_workdir(root: str) -> tuple[ml_collections.ConfigDict, Workdir]:
  """The config a sweep wrote to ``root`` and its Workdir (fingerprints of that config).

  Raises checkpoint.CheckpointError naming the problem if config.json is missing or unreadable.
  """
  path = os.path.join(root, "config.json")
  if not os.path.exists(path):
    raise checkpoint.CheckpointError(f"{root}: no config.json (not a sweep work directory, or the sweep never started)")
  try:
    with open(path) as f:
      cfg = config_lib.config_from_dict(json.load(f))
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise checkpoint.CheckpointError(f"{root}: cannot read config.json: {e}") from e
  return cfg, Workdir(root, fingerprints(cfg))
