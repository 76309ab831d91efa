"""Run settings declared once, as the fields of the library's frozen dataclasses.

A section of the run config (``sections.SECTIONS``: PolicyConfig, TrainConfig, MILConfig, ...) is a
frozen dataclass whose fields are its settings: the default, the comment and the check of each
field live on that dataclass and nowhere else. The ConfigDict that the CLI overrides, config.json
stores and the stage fingerprints hash is built from these fields (``config_dict``), so adding a
setting is one field on one dataclass. Most fields need nothing more; the helpers below mark the
few that do:

  ``derived()``      not a setting: filled in by the pipeline (e.g. the env's observation size),
                     never in the ConfigDict.
  ``fixed(v)``       a library knob the run config leaves at ``v`` (not in the ConfigDict).
  ``optional(t)``    default None, typed ``t`` in the ConfigDict (an ml_collections placeholder,
                     so that ``--config.<section>.<field>=3`` parses as ``t``).
  ``added(v, old)``  default ``v``, added after work directories were written: a config.json
                     without it reads as ``old``, and at ``old`` it is left out of every stage's
                     fingerprint, so those work directories stay valid (``pipeline.workdir``).

This module imports nothing of the package, so every library module can use it.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Iterator

_SETTING = "setting"  # False: not part of the run config
_PLACEHOLDER = "placeholder"  # the ConfigDict type of a None default
_AS_BEFORE = "as_before"  # the value a config.json without the field means


def derived() -> Any:
  """A field the pipeline fills in from elsewhere (None until then); not in the ConfigDict."""
  return dataclasses.field(default=None, metadata={_SETTING: False})


def fixed(default: Any) -> Any:
  """A library field that runs leave at ``default``; not in the ConfigDict."""
  return dataclasses.field(default=default, metadata={_SETTING: False})


def optional(kind: type) -> Any:
  """A setting whose default is None, of type ``kind`` when set."""
  return dataclasses.field(default=None, metadata={_PLACEHOLDER: kind})


def added(default: Any, as_before: Any) -> Any:
  """A setting added after work directories were written; ``as_before`` is what they ran with."""
  return dataclasses.field(default=default, metadata={_AS_BEFORE: as_before})


def setting_fields(kind: type) -> Iterator[dataclasses.Field]:
  """The fields of dataclass ``kind`` that are run settings, in declaration order."""
  return (f for f in dataclasses.fields(kind) if f.metadata.get(_SETTING, True))


def setting_names(kind: type) -> tuple[str, ...]:
  return tuple(f.name for f in setting_fields(kind))


def placeholder_type(f: dataclasses.Field) -> type | None:
  return f.metadata.get(_PLACEHOLDER)


def as_before(kind: type) -> dict[str, Any]:
  """field name -> its "as before" value, for the fields of ``kind`` declared with ``added``."""
  return {f.name: f.metadata[_AS_BEFORE] for f in setting_fields(kind) if _AS_BEFORE in f.metadata}


def settings_of(section: Any) -> dict[str, Any]:
  """The settings of a section instance as a dict (what its ConfigDict section holds)."""
  return {name: getattr(section, name) for name in setting_names(type(section))}


class SettingError(ValueError):
  """A setting out of range; ``field`` names it, so the run config can name ``config.<section>.<field>``."""

  def __init__(self, owner: str, field: str, msg: str):
    self.field = field
    super().__init__(f"{owner}.{field} {msg}")


def check(ok: bool, owner: Any, field: str, msg: str) -> None:
  """Raises SettingError(``owner``'s class name, ``field``, ``msg``) unless ``ok``."""
  if not ok:
    raise SettingError(type(owner).__name__, field, msg)


def check_at_least_one(owner: Any, *names: str) -> None:
  """Each of the fields ``names`` of ``owner`` is an integer >= 1."""
  for name in names:
    value = getattr(owner, name)
    check(_is_int(value) and value >= 1, owner, name, f"must be >= 1, got {value!r}")


def _is_int(value) -> bool:
  import numpy as np  # pylint: disable=import-outside-toplevel
  return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
