"""Robomimic-format HDF5: export of demonstrations and rollouts, import of low-dim datasets.

The layout (robomimic's ``docs/datasets/overview.md``, read by ``robomimic.utils.dataset.
SequenceDataset``); see docs/formats.md for every field::

    data/                       attrs: total (sum of num_samples), env_args (JSON string)
      demo_<i>/                 attrs: num_samples, success (this project's extra)
        obs/<key>               (n, d) float32, one dataset per named observation slice
        next_obs/<key>          (n, d) the observation after each action
        actions                 (n, act_dim) float32
        rewards                 (n,) float64, 1 at the step of success, else 0
        dones                   (n,) int64, 1 at the last step
        states                  (n, nq + nv) float64 MuJoCo [qpos, qvel], when known
    mask/<split>                optional byte-string arrays of demo names (e.g. train, valid)

An exported episode ends at its first success (``Demos.length`` steps, robomimic's demos also
end there), so export -> ``load_robomimic`` gives the same training windows bit for bit.

Observation keys: this project's envs return one flat vector concatenated from named features
(``GripperEnv._obs_keys``); ``obs_layout`` recovers the slices, and the export writes one
dataset per feature under its own name (``eef_pos``, ``fingers``, ``nut_pos``, ...). An env
without such names (any other brax Env) gets a single key ``flat``.

Writes are atomic (a temporary file in the same folder, then ``os.replace``).
"""
from __future__ import annotations

import functools
import json
import os
from typing import Any, Mapping, Optional, Sequence

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from ppguide_jax import checkpoint
from ppguide_jax.data.demos import Demos
from ppguide_jax.data.replay import Replay

# robomimic's EnvType has ROBOSUITE 1, GYM 2, IG_MOMART 3; these MJX tasks are none of them, so
# robomimic can read and train on the data but cannot build the env (disable its rollouts).
ENV_TYPE = 4
FLAT_KEY = "flat"


class RobomimicFormatError(ValueError):
  """A robomimic-format file is unreadable, lacks a key, or disagrees with the caller's env."""


def obs_layout(env: Env) -> dict[str, tuple[int, int]]:
  """Named slices of the env's flat observation.

  Args:
    env: a brax Env; a ``ppguide_jax`` task names its slices (``_obs_keys`` and the
      ``state.info['features']`` they come from), any other env gets one ``flat`` key.

  Returns:
    {key: (start, stop)} in observation order, covering ``[0, env.observation_size)``.
  """
  keys = tuple(getattr(env, "_obs_keys", ()) or ())
  size = int(env.observation_size)
  if not keys:
    return {FLAT_KEY: (0, size)}
  return dict(_named_layout(env, keys, size))


@functools.lru_cache(maxsize=32)
def _named_layout(env: Env, keys: tuple[str, ...], size: int) -> tuple[tuple[str, tuple[int, int]], ...]:
  features = getattr(env, "feature_shapes", None)  # a ppguide_jax task's, without tracing reset
  if features is None:
    features = jax.eval_shape(env.reset, jax.random.key(0)).info["features"]
  layout, start = {}, 0
  for k in keys:
    width = int(np.prod(features[k].shape)) if features[k].shape else 1
    layout[k] = (start, start + width)
    start += width
  if start != size:
    raise ValueError(f"obs_layout: the named features {keys} cover {start} entries, "
                     f"but observation_size is {size}")
  return tuple(layout.items())


def env_args(env: Env, env_name: Optional[str] = None,
             env_kwargs: Optional[Mapping[str, Any]] = None) -> dict:
  """robomimic's ``env_args``: {env_name, type, env_kwargs}; kwargs default to the env's config."""
  name = env_name or getattr(env, "name", None) or type(env).__name__
  if env_kwargs is None:
    config = getattr(env, "config", None)
    env_kwargs = config.to_dict() if hasattr(config, "to_dict") else {}
  return {"env_name": str(name), "type": ENV_TYPE, "env_kwargs": _jsonable(dict(env_kwargs))}


def _jsonable(x):
  if isinstance(x, Mapping):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.generic):
    return x.item()
  if isinstance(x, (str, int, float, bool)) or x is None:
    return x
  return str(x)


def _tuples(x):
  if isinstance(x, list):
    return tuple(_tuples(v) for v in x)
  return x


def make_env_from_file(path: str | os.PathLike):
  """Rebuilds the ``ppguide_jax`` task of an exported file (``make_env(env_name, **env_kwargs)``)."""
  from ppguide_jax.envs import make_env
  args = read_env_args(path)
  kwargs = {k: _tuples(v) for k, v in args.get("env_kwargs", {}).items()}
  return make_env(args["env_name"], **kwargs)


def read_env_args(path: str | os.PathLike) -> dict:
  """The decoded ``data.attrs['env_args']`` of a file."""
  path = os.fspath(path)
  with _open(path) as f:
    data = _group(f, path, "data")
    if "env_args" not in data.attrs:
      raise RobomimicFormatError(f"{path}: missing attribute data.attrs['env_args']")
    try:
      return json.loads(data.attrs["env_args"])
    except (TypeError, ValueError) as e:
      raise RobomimicFormatError(f"{path}: data.attrs['env_args'] is not JSON: {e}") from e


def train_valid_split(num_episodes: int, valid_fraction: float, key: jax.Array) -> dict[str, np.ndarray]:
  """A seeded split of episode indices into {"train", "valid"} (for ``splits=``)."""
  if not 0.0 <= valid_fraction < 1.0:
    raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
  perm = np.asarray(jax.random.permutation(key, num_episodes))
  n_valid = int(round(valid_fraction * num_episodes))
  return {"train": np.sort(perm[n_valid:]), "valid": np.sort(perm[:n_valid])}


# --- export ---------------------------------------------------------------------------------------


def export_demos(path: str | os.PathLike, demos: Demos, env: Env, *,
                 states: Optional[np.ndarray] = None, final_obs: Optional[np.ndarray] = None,
                 splits: Optional[Mapping[str, Sequence[int]]] = None,
                 env_name: Optional[str] = None, env_kwargs: Optional[Mapping[str, Any]] = None) -> None:
  """Writes episodes to a robomimic-format HDF5 file, atomically.

  Episode i keeps its first ``demos.length[i]`` steps (to the step of success inclusive).

  Args:
    path: the .hdf5 file to write (its folder is created).
    demos: Demos with obs (N, H, obs_dim), actions (N, H, act_dim), length (N,), success (N,).
    env: the env they come from (obs layout, action size, env_args).
    states: optional (N, H, S) MuJoCo state before each action (e.g. [qpos, qvel]).
    final_obs: optional (N, obs_dim) observation after step H (only used for episodes of
      length H; without it their last next_obs repeats their last obs).
    splits: optional {name: episode indices} written as ``mask/<name>``.
    env_name, env_kwargs: override the env's name and config in ``env_args``.

  Raises:
    ValueError: inconsistent shapes, an action size other than the env's, or a bad split.
  """
  obs, actions = np.asarray(demos.obs, np.float32), np.asarray(demos.actions, np.float32)
  length, success = np.asarray(demos.length, np.int64), np.asarray(demos.success, bool)
  n, h = obs.shape[:2] if obs.ndim == 3 else (None, None)
  if obs.ndim != 3 or actions.shape[:2] != (n, h) or length.shape != (n,) or success.shape != (n,):
    raise ValueError(f"export: inconsistent Demos shapes obs {obs.shape}, actions {actions.shape}, "
                     f"length {length.shape}, success {success.shape}")
  if obs.shape[2] != env.observation_size:
    raise ValueError(f"export: obs_dim {obs.shape[2]} != the env's observation_size {env.observation_size}")
  if actions.shape[2] != env.action_size:
    raise ValueError(f"export: act_dim {actions.shape[2]} != the env's action_size {env.action_size}")
  if n == 0:
    raise ValueError("export: no episode to write")
  if np.any(length < 1) or np.any(length > h):
    raise ValueError(f"export: length must lie in [1, {h}], got {length.tolist()}")
  if states is not None:
    states = np.asarray(states, np.float64)
    if states.ndim != 3 or states.shape[:2] != (n, h):
      raise ValueError(f"export: states must be ({n}, {h}, state_dim), got {states.shape}")
  if final_obs is not None:
    final_obs = np.asarray(final_obs, np.float32)
    if final_obs.shape != (n, obs.shape[2]):
      raise ValueError(f"export: final_obs must be ({n}, {obs.shape[2]}), got {final_obs.shape}")
  layout = obs_layout(env)
  episodes = []
  for i in range(n):
    m = int(length[i])
    following = obs[i, m] if m < h else (final_obs[i] if final_obs is not None else obs[i, m - 1])
    next_obs = np.concatenate([obs[i, 1:m], following[None]])
    rewards = np.zeros((m,), np.float64)
    rewards[-1] = float(success[i])
    dones = np.zeros((m,), np.int64)
    dones[-1] = 1
    episodes.append({"obs": obs[i, :m], "next_obs": next_obs, "actions": actions[i, :m],
                     "rewards": rewards, "dones": dones, "success": bool(success[i]),
                     "states": None if states is None else states[i, :m]})
  _write(os.fspath(path), episodes, layout, env_args(env, env_name, env_kwargs), splits)


def export_rollouts(path: str | os.PathLike, replay: Replay, env: Env, *,
                    splits: Optional[Mapping[str, Sequence[int]]] = None,
                    env_name: Optional[str] = None, env_kwargs: Optional[Mapping[str, Any]] = None) -> None:
  """Writes replayed policy rollouts (``data.replay.replay_rollout``) like ``export_demos``.

  States are [qpos, qvel] when the replay has them; every next_obs is the true one.
  """
  if replay.obs.ndim != 3:
    raise ValueError(f"export_rollouts: replay.obs must be (E, T + 1, obs_dim), got {replay.obs.shape}")
  states = None
  if replay.qpos is not None and replay.qvel is not None:
    states = np.concatenate([np.asarray(replay.qpos), np.asarray(replay.qvel)], axis=-1)[:, :-1]
  export_demos(path, replay.to_demos(), env, states=states, final_obs=np.asarray(replay.obs[:, -1]),
               splits=splits, env_name=env_name, env_kwargs=env_kwargs)


def _write(path: str, episodes: list[dict], layout: Mapping[str, tuple[int, int]], args: dict,
           splits: Optional[Mapping[str, Sequence[int]]]) -> None:
  names = [f"demo_{i}" for i in range(len(episodes))]
  split_names = {}
  for split, idx in (splits or {}).items():
    idx = np.asarray(idx, np.int64).reshape(-1)
    if np.any(idx < 0) or np.any(idx >= len(episodes)) or len(np.unique(idx)) != idx.size:
      raise ValueError(f"export: split {split!r} must hold distinct indices in [0, {len(episodes)}), got {idx.tolist()}")
    split_names[str(split)] = np.array([names[i].encode() for i in idx], dtype="S")
  with checkpoint.atomic_path(path, suffix=".tmp") as tmp:
    with h5py.File(tmp, "w") as f:
      data = f.create_group("data")
      total = 0
      for name, ep in zip(names, episodes):
        g = data.create_group(name)
        for group, array in (("obs", ep["obs"]), ("next_obs", ep["next_obs"])):
          sub = g.create_group(group)
          for key, (lo, hi) in layout.items():
            sub.create_dataset(key, data=array[:, lo:hi])
        for key in ("actions", "rewards", "dones", "states"):
          if ep[key] is not None:
            g.create_dataset(key, data=ep[key])
        g.attrs["num_samples"] = int(ep["actions"].shape[0])
        g.attrs["success"] = ep["success"]
        total += int(ep["actions"].shape[0])
      data.attrs["total"] = total
      data.attrs["env_args"] = json.dumps(args)
      # This project's extras: the obs keys in the order they make the flat observation.
      data.attrs["obs_keys"] = json.dumps(list(layout))
      if split_names:
        mask = f.create_group("mask")
        for split, arr in split_names.items():
          mask.create_dataset(split, data=arr)


# --- import ---------------------------------------------------------------------------------------


def _open(path: str) -> h5py.File:
  if not os.path.exists(path):
    raise FileNotFoundError(f"robomimic file not found: {path}")
  try:
    return h5py.File(path, "r")
  except OSError as e:
    raise RobomimicFormatError(f"{path}: not a readable HDF5 file (corrupt or truncated?): {e}") from e


def _group(f: h5py.File, path: str, key: str) -> h5py.Group:
  try:
    node = f[key]
  except KeyError:
    raise RobomimicFormatError(f"{path}: missing group {key!r}") from None
  except (OSError, RuntimeError) as e:
    raise RobomimicFormatError(f"{path}: cannot read {key!r} (corrupt or truncated?): {e}") from e
  if not isinstance(node, h5py.Group):
    raise RobomimicFormatError(f"{path}: {key!r} is not a group")
  return node


def _read(f: h5py.File, path: str, key: str, available: Optional[Sequence[str]] = None) -> np.ndarray:
  try:
    node = f[key]
  except KeyError:
    hint = f"; available: {sorted(available)}" if available is not None else ""
    raise RobomimicFormatError(f"{path}: missing key {key!r}{hint}") from None
  except (OSError, RuntimeError) as e:
    raise RobomimicFormatError(f"{path}: cannot read {key!r} (corrupt or truncated?): {e}") from e
  if not isinstance(node, h5py.Dataset):
    raise RobomimicFormatError(f"{path}: {key!r} is not a dataset")
  try:
    return node[()]
  except (OSError, RuntimeError, ValueError) as e:
    raise RobomimicFormatError(f"{path}: cannot read {key!r} (corrupt or truncated?): {e}") from e


def _demo_names(f: h5py.File, path: str, filter_key: Optional[str]) -> list[str]:
  if filter_key is not None:
    raw = _read(f, path, f"mask/{filter_key}")
    names = [n.decode("utf-8") if isinstance(n, bytes) else str(n) for n in np.atleast_1d(raw)]
  else:
    names = [k for k in _group(f, path, "data").keys() if k.startswith("demo_")]
  try:
    names.sort(key=lambda n: int(n[len("demo_"):]))
  except ValueError:
    raise RobomimicFormatError(f"{path}: demo names must be demo_<int>, got {names}") from None
  if not names:
    raise RobomimicFormatError(f"{path}: no demo_<i> group under 'data'"
                               + (f" in mask/{filter_key}" if filter_key else ""))
  return names


def file_obs_keys(path: str | os.PathLike) -> list[str]:
  """The obs keys an ``export_demos`` file was written with, in observation order."""
  path = os.fspath(path)
  with _open(path) as f:
    data = _group(f, path, "data")
    if "obs_keys" not in data.attrs:
      raise RobomimicFormatError(f"{path}: no data.attrs['obs_keys'] (not written by ppguide_jax): "
                                 "pass obs_keys explicitly")
    return list(json.loads(data.attrs["obs_keys"]))


def load_robomimic(path: str | os.PathLike, obs_keys: Optional[Sequence[str]] = None,
                   action_size: Optional[int] = None, *, filter_key: Optional[str] = None) -> Demos:
  """Reads a low-dim robomimic-format file as base-policy training demonstrations.

  Args:
    path: the .hdf5 file.
    obs_keys: observation keys under ``data/demo_<i>/obs/``, concatenated in this order into
      the flat observation (each (n,) or (n, d)); None reads the order an ``export_demos`` file
      stores (``data.attrs['obs_keys']``).
    action_size: when given, every demo's actions must be (n, action_size), e.g. the env's
      ``action_size``.
    filter_key: read only the demos listed in ``mask/<filter_key>`` (e.g. "train").

  Returns:
    Demos, demos in ``demo_<i>`` order (numeric), padded to the longest with its last step
    repeated: obs (N, H, sum d) float32, actions (N, H, act_dim) float32, length (N,) = each
    demo's num_samples, success (N,) from the demo attribute ``success`` when present, else
    from ``rewards`` (any > 0) when present, else True (robomimic's human demos all succeed).

  Raises:
    FileNotFoundError: naming the file, when it does not exist.
    RobomimicFormatError (a ValueError): naming the file and the key, for a file that is not
      HDF5 or is truncated, a missing group or key, a wrong action size, lengths that disagree,
      non-low-dim observations or NaN / inf values.
  """
  path = os.fspath(path)
  if obs_keys is None:
    obs_keys = file_obs_keys(path)
  obs_keys = [str(k) for k in obs_keys]
  if not obs_keys:
    raise ValueError("load_robomimic: obs_keys is empty")
  obs_list, act_list, succ_list = [], [], []
  with _open(path) as f:
    for name in _demo_names(f, path, filter_key):
      demo = _group(f, path, f"data/{name}")
      actions = np.asarray(_read(f, path, f"data/{name}/actions", list(demo.keys())))
      if actions.ndim != 2 or actions.shape[0] < 1:
        raise RobomimicFormatError(f"{path}: 'data/{name}/actions' must be (n >= 1, act_dim), got {actions.shape}")
      if action_size is not None and actions.shape[1] != action_size:
        raise RobomimicFormatError(f"{path}: 'data/{name}/actions' has action size {actions.shape[1]}, "
                                   f"the env's is {action_size}")
      if act_list and actions.shape[1] != act_list[0].shape[1]:
        raise RobomimicFormatError(f"{path}: 'data/{name}/actions' has action size {actions.shape[1]}, "
                                   f"earlier demos {act_list[0].shape[1]}")
      n = actions.shape[0]
      if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != n:
        raise RobomimicFormatError(f"{path}: data/{name} attrs num_samples={int(demo.attrs['num_samples'])} "
                                   f"but 'data/{name}/actions' has {n} rows")
      obs_group = _group(f, path, f"data/{name}/obs")
      parts = []
      for key in obs_keys:
        x = np.asarray(_read(f, path, f"data/{name}/obs/{key}", list(obs_group.keys())))
        x = x.reshape(n, 1) if x.ndim == 1 and x.shape[0] == n else x
        if x.ndim != 2:
          raise RobomimicFormatError(f"{path}: 'data/{name}/obs/{key}' has shape {x.shape}; only low-dim "
                                     "(n,) or (n, d) observations can be read")
        if x.shape[0] != n:
          raise RobomimicFormatError(f"{path}: 'data/{name}/obs/{key}' has {x.shape[0]} rows, "
                                     f"'data/{name}/actions' {n}")
        parts.append(x.astype(np.float32))
      obs = np.concatenate(parts, axis=1)
      if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(actions))):
        raise RobomimicFormatError(f"{path}: data/{name} has NaN or inf in its obs or actions")
      if "success" in demo.attrs:
        success = bool(demo.attrs["success"])
      elif "rewards" in demo:
        success = bool(np.any(np.asarray(_read(f, path, f"data/{name}/rewards")) > 0))
      else:
        success = True
      obs_list.append(obs)
      act_list.append(actions.astype(np.float32))
      succ_list.append(success)
  if len({o.shape[1] for o in obs_list}) != 1:
    raise RobomimicFormatError(f"{path}: obs keys {obs_keys} have different widths across demos")
  lengths = np.array([a.shape[0] for a in act_list], np.int32)
  horizon = int(lengths.max())
  pad = lambda x: np.concatenate([x, np.repeat(x[-1:], horizon - x.shape[0], axis=0)])
  return Demos(obs=jnp.asarray(np.stack([pad(o) for o in obs_list])),
               actions=jnp.asarray(np.stack([pad(a) for a in act_list])),
               length=jnp.asarray(lengths), success=jnp.asarray(np.array(succ_list, bool)))
