"""Checkpoint series on disk (orbax-checkpoint) and atomic array / pytree files.

A policy directory holds two orbax ``CheckpointManager`` folders:
  ``series/<epoch>/``  the EMA policy (``PolicyParams``: network + normaliser) at each saved epoch,
                       all kept; this is what rollouts and evaluation load.
  ``resume/<epoch>/``  the full training state at the latest save only, to resume training.
Orbax writes each step to a temporary folder and renames it when complete, so a killed process
never leaves a half-written checkpoint that looks finished.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from typing import Any, Callable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization


class CheckpointError(RuntimeError):
  """A checkpoint is missing, incomplete or unreadable."""


def _manager(directory: str, max_to_keep: int | None) -> ocp.CheckpointManager:
  return ocp.CheckpointManager(
      os.path.abspath(directory),
      options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                           enable_async_checkpointing=False))


def save(directory: str, step: int, tree: Any, *, max_to_keep: int | None = None) -> None:
  """Saves ``tree`` as step ``step`` under ``directory`` (atomically); overwrites nothing."""
  with _manager(directory, max_to_keep) as mngr:
    if step in mngr.all_steps():
      return
    mngr.save(int(step), args=ocp.args.StandardSave(jax.device_get(tree)))
    mngr.wait_until_finished()


def saved_steps(directory: str) -> list[int]:
  """Sorted steps with a complete checkpoint under ``directory`` ([] if none)."""
  if not os.path.isdir(directory):
    return []
  with _manager(directory, None) as mngr:
    return sorted(int(s) for s in mngr.all_steps())


def restore(directory: str, step: int, like: Any) -> Any:
  """Restores step ``step`` with the structure, shapes and dtypes of ``like``.

  Raises:
    CheckpointError naming the folder when the step is missing or cannot be read.
  """
  steps = saved_steps(directory)
  if step not in steps:
    raise CheckpointError(f"no checkpoint for step {step} in {directory} (saved: {steps})")
  abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
  try:
    with _manager(directory, None) as mngr:
      return mngr.restore(int(step), args=ocp.args.StandardRestore(abstract))
  except Exception as e:  # orbax raises many types for truncated / mismatched files
    raise CheckpointError(f"cannot read checkpoint step {step} in {directory}: {e}") from e


def restore_stacked(directory: str, steps: Sequence[int], like: Any) -> Any:
  """Restores several steps and stacks them: every leaf gets a leading axis of len(steps)."""
  trees = [restore(directory, s, like) for s in steps]
  return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _umask() -> int:
  """The process's umask (read by setting it and restoring it at once)."""
  mask = os.umask(0o022)
  os.umask(mask)
  return mask


def _fsync_dir(directory: str) -> None:
  """Syncs a folder's entries (a rename's new name) where the platform allows it."""
  try:
    fd = os.open(directory, os.O_RDONLY)
  except OSError:
    return
  try:
    os.fsync(fd)
  except OSError:
    pass  # some file systems refuse fsync on a folder
  finally:
    os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str, suffix: str = "") -> Iterator[str]:
  """A temporary path beside ``path`` for a writer that needs a file name (h5py, a video
  encoder): on leaving the block without an error the file is synced and renamed onto ``path``;
  on an error (Ctrl-C included) it is removed and ``path`` is left as it was.

  ``suffix`` keeps the extension a writer reads the format from (e.g. ".mp4"). The file gets the
  mode of an ordinary new file (0666 less the umask, not mkstemp's 0600), and the folder is synced
  after the rename so that the new name survives a crash too.
  """
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=suffix)
  os.close(fd)
  try:
    yield tmp
    with open(tmp, "rb+") as f:
      os.fchmod(f.fileno(), 0o666 & ~_umask())
      os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(directory)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _atomic_write(path: str, write: Callable[[Any], None]) -> None:
  """``write(file object)`` into ``path`` atomically (``atomic_path``)."""
  with atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      write(f)


def save_arrays(path: str, arrays: Mapping[str, Any]) -> None:
  """Writes a dict of arrays as .npz, atomically (temporary file + rename)."""
  host = {k: np.asarray(jax.device_get(v)) for k, v in arrays.items()}
  _atomic_write(path, lambda f: np.savez(f, **host))


def save_text(path: str, text: str) -> None:
  """Writes a text file (UTF-8) atomically."""
  data = text.encode("utf-8")
  _atomic_write(path, lambda f: f.write(data))


def load_arrays(path: str) -> dict[str, np.ndarray]:
  """Reads an .npz written by ``save_arrays``; CheckpointError naming the file if missing or corrupt."""
  if not os.path.exists(path):
    raise CheckpointError(f"missing file {path}")
  try:
    with np.load(path, allow_pickle=False) as z:
      return {k: z[k] for k in z.files}
  except Exception as e:
    raise CheckpointError(f"cannot read {path} (corrupt or not an .npz file): {e}") from e


def save_tree(path: str, tree: Any) -> None:
  """Serialises a pytree of arrays (flax msgpack) atomically."""
  data = serialization.to_bytes(jax.device_get(tree))
  _atomic_write(path, lambda f: f.write(data))


def load_tree(path: str, like: Any) -> Any:
  """Reads a pytree written by ``save_tree`` into the structure of ``like``."""
  if not os.path.exists(path):
    raise CheckpointError(f"missing file {path}")
  try:
    with open(path, "rb") as f:
      return serialization.from_bytes(like, f.read())
  except Exception as e:
    raise CheckpointError(f"cannot read {path} (corrupt or of another structure): {e}") from e


def array_digest(arrays: Sequence[Any], prefix: str = "", suffix: str = "") -> str:
  """sha256 (hex) of ``prefix``, each array's dtype, shape and bytes in order, then ``suffix``: the
  identity of a cached batch's arguments (``pipeline/batches.py``, ``rollout.branch.BatchStore``)."""
  h = hashlib.sha256(prefix.encode())
  for a in arrays:
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype}{a.shape}".encode())
    h.update(a.tobytes())
  h.update(suffix.encode())
  return h.hexdigest()
