"""Running a method's evaluation items in equal batches, sharded over the local devices, each
finished batch cached in the stage folder so that an interrupted method resumes at its last
finished batch.

A batch here is a set of evaluation items (cell x episode) run by one compiled call; the config
calls its size ``eval.chunk`` (a field name the stage fingerprints fix), which is no action chunk.
"""
from __future__ import annotations

import glob
import os
import time

import jax
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.pipeline.adapters import log
from ppguide_jax.rollout.batching import even_batches


def _mesh_sharding():
  devices = jax.local_devices()
  mesh = jax.sharding.Mesh(np.asarray(devices), ("items",))
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("items")), len(devices)


def run_items(fn, params, guide_params, mask, keys, z_idx, w_sr, w_fr, max_items: int, desc: str,
              extra: tuple = (), batch: int | None = None, cache: str | None = None) -> np.ndarray:
  """Runs items in equal batches of at most ``max_items`` (one compile), sharded over local devices.

  keys: (n, 2) uint32 raw episode keys; z_idx, w_sr, w_fr and each array of ``extra`` (further
  per-item arguments of ``fn``, after w_fr): (n,). Returns (C, n) bool; an outcome evaluator's
  (``evaluate.make_evaluator(outcomes=True)``) dict of (C, n, ...) arrays instead.
  The n items are split into ceil(n / max_items) equal batches (rounded up to a multiple of the
  device count), so 1200 items with max_items 1024 run as 2 x 600, not 2 x 1024 with 848 padded;
  a set smaller than ``max_items`` runs at its own size (one more compiled shape, cached by jit).
  With ``batch`` every batch has exactly that size instead (one compiled shape shared by calls
  with different n, e.g. a method's validation and test items). The last batch is padded with
  copies of the first item, whose results are dropped.
  With ``cache`` (a path prefix) each finished batch is written to ``<cache>.<i>.npz`` (atomically,
  with a digest of its items' arguments) and a rerun takes a batch from there when the digest
  matches, so an interrupted method resumes at its last finished batch; ``clear_batches`` removes
  the files once the method's result is written.
  """
  sharding, ndev = _mesh_sharding()
  n = keys.shape[0]
  if batch is None:
    size, n_pad = even_batches(n, max_items, ndev)
  else:
    size = -(-int(batch) // ndev) * ndev
    n_pad = -(-n // size) * size
  pad = lambda x: np.concatenate([x, np.repeat(x[:1], n_pad - n, axis=0)]) if n_pad > n else x
  arrays = [pad(np.asarray(x)) for x in (keys, z_idx, w_sr, w_fr) + tuple(extra)]
  from tqdm.auto import tqdm
  # Counts episodes (items x checkpoints), so the ETA is in the unit a person plans with; the
  # first batch includes the compile.
  leaves = jax.tree.leaves(params)
  num_ckpt = int(leaves[0].shape[0]) if leaves and getattr(leaves[0], "ndim", 0) else None
  bar = tqdm(total=n * num_ckpt if num_ckpt else None, desc=desc, unit="episode", leave=False)
  outs = []
  for i, s in enumerate(range(0, n_pad, size)):
    host = [x[s:s + size] for x in arrays]
    path = f"{cache}.{i:03d}.npz" if cache else None
    digest = _batch_digest(host, mask, min(size, n - s)) if cache else ""
    cached = load_batch(path, digest, "evaluation") if cache else None
    # An evaluator says whether it returns outcomes (``fn.outcomes``): a batch of the other kind (a
    # success-only run resumed by an outcome evaluator, or the reverse) runs again.
    if cached is not None and ("success" in cached) == getattr(fn, "outcomes", "success" not in cached):
      log(f"[evaluation] ignoring {os.path.basename(path)}: written by an evaluator of other outputs")
      cached = None
    if cached is not None:
      cached.pop("wall_s", None)
      outs.append(cached["success"] if "success" in cached else  # else an outcome evaluator's batch
                  {k[len("outcome/"):]: v for k, v in cached.items()})
    else:
      start = time.time()
      args = [jax.device_put(x, sharding) for x in host]
      # A lane-refill evaluator never runs the padded items (num_valid); a fixed one runs them all.
      kw = {"num_valid": min(size, n - s)} if getattr(fn, "num_lanes", 0) else {}
      outs.append(jax.tree.map(np.asarray, jax.device_get(fn(params, guide_params, *args, mask, **kw))))
      if cache:
        saved = ({f"outcome/{k}": v for k, v in outs[-1].items()} if isinstance(outs[-1], dict)
                 else {"success": outs[-1]})
        checkpoint.save_arrays(path, saved | {"digest": np.asarray(digest), "wall_s": np.float32(time.time() - start)})
    num_ckpt = _num_checkpoints(outs[-1])
    if bar.total is None:
      bar.total = n * num_ckpt
    bar.update(max(0, min(size, n - s)) * num_ckpt)
  bar.close()
  return jax.tree.map(lambda *parts: np.concatenate(parts, axis=1)[:, :n], *outs)


def _num_checkpoints(out) -> int:
  """C of one batch's (C, B) success array or outcome dict."""
  return int((out["success"] if isinstance(out, dict) else out).shape[0])


def _batch_digest(host: list, mask, num_valid: int) -> str:
  """sha256 of a batch's per-item arguments, the guided-step mask and the count of real items."""
  return checkpoint.array_digest(host + ([] if mask is None else [np.asarray(mask)]), suffix=str(num_valid))


def load_batch(path: str, digest: str, stage: str) -> dict | None:
  """A cached batch's arrays (its ``digest`` entry removed) if the file exists, reads and has this
  digest, else None (a file the interruption cut, or one written for other items, is said and
  ignored: the batch runs again)."""
  if not os.path.exists(path):
    return None
  try:
    r = checkpoint.load_arrays(path)
  except checkpoint.CheckpointError as e:
    log(f"[{stage}] ignoring unreadable batch file: {e}")
    return None
  if str(r.pop("digest", "")) != digest:
    log(f"[{stage}] ignoring {os.path.basename(path)}: written for other items")
    return None
  return r


def batches_wall_s(cache: str) -> float:
  """Seconds the cached batches of ``cache`` took when they ran (0 if none)."""
  total = 0.0
  for path in glob.glob(f"{glob.escape(cache)}.*.npz"):
    try:
      total += float(checkpoint.load_arrays(path).get("wall_s", 0.0))
    except checkpoint.CheckpointError:
      pass
  return total


def clear_batches(cache: str) -> None:
  for path in glob.glob(f"{glob.escape(cache)}.*.npz"):
    os.remove(path)


def run_cell(fn, params, guide_params, mask, keys, z_i: int, w_sr: float, w_fr: float, max_items: int,
             desc: str, shift: float = 0.0, rep_alt: bool = False, batch: int | None = None,
             cache: str | None = None) -> np.ndarray:
  """One grid cell (z index, w_sr, w_fr[, shift, repulsion]) on every episode key, as the test split runs it.

  keys: (n, 2) uint32 raw episode keys. Returns (C, n) bool success.
  """
  n = keys.shape[0]
  full = lambda v, dt: np.full((n,), v, dt)
  return run_items(fn, params, guide_params, mask, keys, full(z_i, np.int32), full(w_sr, np.float32),
                   full(w_fr, np.float32), max_items, desc, extra=(full(shift, np.float32), full(rep_alt, bool)),
                   batch=batch, cache=cache)
