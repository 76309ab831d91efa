"""Resume a GPU evaluation on a fresh machine from the per-method files an earlier machine returned.

A device machine may be gone before the sweep's evaluation finishes. With deterministic kernels
the stages before the evaluation rebuild identically on a fresh machine of the same card, so the
earlier machine's finished per-method evaluation files stay valid, provided the rebuilt stages
really are the same. This tool checks that by content digests and only then puts the files back:

  # on the machine that has the earlier run's files (once): record the digests of the stages before the evaluation
  python -m benchmarks.restore_eval digest --workdir=<earlier workdir> --out=<dir>/digests.json
  # on the fresh machine, after `experiments.sweep ... --until=branches`:
  python -m benchmarks.restore_eval restore --workdir=<workdir> --source=<dir>

<dir> holds digests.json and evaluation.partial/ (the returned per-method files and fingerprint).
A branches stage cut short comes back as <dir>/branches.partial/ (its fingerprint and its finished
batches, ``chunks/``): stop the rebuild before it (``--until=classifiers``) and ``restore`` puts the
batches back after the stages before it matched, so the stage resumes after its last batch (each
batch is read only if its digest, that of the states it ran, is the rebuilt run's).
A finished stage of STAGES that was copied whole (``<dir>/<stage>/stage.json`` and every file it
lists, e.g. the branches stage, 200 s on an H100) need not be rebuilt: stop the rebuild before it
(``--until=classifiers``) and ``restore`` copies it in, after checking its files against the
sizes and sha256 in its stage.json and against digests.json, and after the stages before it
matched. The pipeline then takes it as done (its fingerprint is the config's).
Digests are of the contents (an .npz's arrays in name order, bytes of anything else): an .npz's bytes carry
zip timestamps, its arrays do not.
"""
import argparse
import hashlib
import json
import os
import shutil
import sys

import numpy as np

from benchmarks import repro
from ppguide_jax.pipeline.api import file_checksums

# The stages whose outputs the evaluation reads (demos / policy / rollouts are too large to come
# back; the classifiers, the MIL and the branches' value guide are computed from them, so a
# difference upstream shows there).
STAGES = ("mil", "relabel", "classifiers", "branches")
SUFFIXES = (".npz", ".msgpack", "fingerprint")
# Stages whose unfinished folder (<stage>.partial/: its fingerprint and finished batches) may come back.
PARTIALS = ("branches", "evaluation")


def content_digest(path: str) -> str:
  """SHA-256 of an .npz's arrays in name order (shapes, dtypes, bytes) or of another file's bytes."""
  if path.endswith(".npz"):
    with np.load(path, allow_pickle=False) as z:
      return repro.digest({k: z[k] for k in z.files})
  with open(path, "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()


def stage_digests_of(d: str) -> dict[str, str]:
  """{file: digest} of one stage folder's outputs."""
  return {name: content_digest(os.path.join(d, name)) for name in sorted(os.listdir(d)) if name.endswith(SUFFIXES)}


def stage_digests(workdir: str) -> dict[str, str]:
  """{"<stage>/<file>": digest} for the outputs of STAGES found in ``workdir``."""
  out = {}
  for stage in STAGES:
    d = os.path.join(workdir, stage)
    if os.path.isdir(d):
      out.update({f"{stage}/{k}": v for k, v in stage_digests_of(d).items()})
  return out


def whole_stage(source: str, stage: str) -> str | None:
  """``source``/<stage> if it holds a finished stage whose files all match its stage.json (sizes
  and sha256); else None."""
  d = os.path.join(source, stage)
  try:
    with open(os.path.join(d, "stage.json")) as f:
      listed = json.load(f)["files"]
  except (OSError, ValueError, KeyError, TypeError):
    return None
  return d if listed and file_checksums(d) == {k: list(v) for k, v in listed.items()} else None


def _partial(source: str, stage: str) -> bool:
  """Whether ``source`` holds ``<stage>.partial/`` with its fingerprint (the run it belongs to)."""
  return os.path.isfile(os.path.join(source, stage + ".partial", "fingerprint"))


def _copy_in(src: str, dst: str) -> None:
  """Copies the folder ``src`` to ``dst`` atomically (a temporary folder, then a rename)."""
  tmp = dst + ".restore_tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  shutil.copytree(src, tmp)
  os.replace(tmp, dst)


def restore(workdir: str, source: str) -> str:
  """Checks ``workdir``'s rebuilt stages against ``source``/digests.json, copies in the stages
  that were not rebuilt from ``source`` (whole, checked; only after the rebuilt ones) and
  the unfinished stages of ``source`` (evaluation.partial, branches.partial). Returns what it did;
  raises SystemExit naming the files that differ or are missing (then nothing is copied)."""
  with open(os.path.join(source, "digests.json")) as f:
    want = json.load(f)
  have = stage_digests(workdir)
  wanted = [s for s in STAGES if any(k.startswith(s + "/") for k in want)]
  rebuilt = [s for s in wanted if os.path.isdir(os.path.join(workdir, s))]
  # Stages missing from the rebuild may come from `source` when they follow every rebuilt one.
  later = wanted[len(rebuilt):] if wanted[:len(rebuilt)] == rebuilt else []
  taken = {s: d for s in later if (d := whole_stage(source, s)) is not None}
  for s, d in taken.items():
    have.update({f"{s}/{k}": v for k, v in stage_digests_of(d).items()})
  missing = sorted(k for k in want if k not in have)
  differ = sorted(k for k in want if k in have and have[k] != want[k])
  if missing or differ:
    raise SystemExit(f"restore_eval: the rebuilt stages are not the ones the files came from "
                     f"(missing: {missing or 'none'}; different: {differ or 'none'}); nothing restored, "
                     f"the evaluation will run from the start")
  partials = [s for s in PARTIALS if _partial(source, s) and not (s == "branches" and "branches" in taken)]
  if not partials:
    raise SystemExit(f"restore_eval: {source} holds no unfinished stage to resume "
                     f"({', '.join(p + '.partial/' for p in PARTIALS)} with its fingerprint)")
  if any(os.path.exists(os.path.join(workdir, s)) or os.path.exists(os.path.join(workdir, s + ".partial"))
         for s in partials):
    return f"restore_eval: {workdir} already has an evaluation or branches stage of its own; nothing restored"
  for s, d in taken.items():
    _copy_in(d, os.path.join(workdir, s))
  done = []
  for s in partials:
    dst = os.path.join(workdir, s + ".partial")
    _copy_in(os.path.join(source, s + ".partial"), dst)
    done += sorted(os.path.relpath(os.path.join(r, f), dst) for r, _, fs in os.walk(dst) for f in fs
                   if f != "fingerprint")
  whole = f"; stages taken whole: {sorted(taken)}" if taken else ""
  return f"restore_eval: {len(want)} stage files match{whole}; restored {done}"


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  sub = p.add_subparsers(dest="cmd", required=True)
  d = sub.add_parser("digest")
  d.add_argument("--workdir", required=True)
  d.add_argument("--out", required=True)
  r = sub.add_parser("restore")
  r.add_argument("--workdir", required=True)
  r.add_argument("--source", required=True)
  args = p.parse_args(argv)
  if args.cmd == "digest":
    digests = stage_digests(args.workdir)
    if not digests:
      sys.exit(f"restore_eval: no outputs of {STAGES} in {args.workdir}")
    with open(args.out, "w") as f:
      json.dump(digests, f, indent=1, sort_keys=True)
    print(f"wrote {len(digests)} digests to {args.out}")
  else:
    print(restore(args.workdir, args.source))


if __name__ == "__main__":
  main()
