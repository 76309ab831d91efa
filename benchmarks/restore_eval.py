"""Resume a GPU evaluation on a fresh machine from the per-method files an earlier machine returned.

A device machine may be gone before the sweep's evaluation finishes. With deterministic kernels
the stages before the evaluation rebuild identically on a fresh machine of the same card, so the
earlier machine's finished per-method evaluation files stay valid, provided the rebuilt stages
really are the same. This tool checks that by content digests and only then puts the files back:

  # where the files came back (once): record the digests of the stages before the evaluation
  python -m benchmarks.restore_eval digest --workdir=<returned workdir> --out=<dir>/digests.json
  # on the fresh machine, after `experiments.sweep ... --until=branches`:
  python -m benchmarks.restore_eval restore --workdir=<workdir> --source=<dir>

<dir> holds digests.json and evaluation.partial/ (the returned per-method files and fingerprint).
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

# The stages whose outputs the evaluation reads (demos / policy / rollouts are too large to come
# back; the classifiers, the MIL and the branches' value guide are computed from them, so a
# difference upstream shows there).
STAGES = ("mil", "relabel", "classifiers", "branches")
SUFFIXES = (".npz", ".msgpack", "fingerprint")


def content_digest(path: str) -> str:
  """SHA-256 of an .npz's arrays in name order (shapes, dtypes, bytes) or of another file's bytes."""
  if path.endswith(".npz"):
    with np.load(path, allow_pickle=False) as z:
      return repro.digest({k: z[k] for k in z.files})
  with open(path, "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()


def stage_digests(workdir: str) -> dict[str, str]:
  """{"<stage>/<file>": digest} for the outputs of STAGES found in ``workdir``."""
  out = {}
  for stage in STAGES:
    d = os.path.join(workdir, stage)
    if not os.path.isdir(d):
      continue
    for name in sorted(os.listdir(d)):
      if name.endswith(SUFFIXES):
        out[f"{stage}/{name}"] = content_digest(os.path.join(d, name))
  return out


def restore(workdir: str, source: str) -> str:
  """Checks ``workdir``'s rebuilt stages against ``source``/digests.json and copies
  ``source``/evaluation.partial into ``workdir``. Returns what it did; raises SystemExit naming
  the files that differ or are missing (then nothing is copied)."""
  with open(os.path.join(source, "digests.json")) as f:
    want = json.load(f)
  have = stage_digests(workdir)
  missing = sorted(k for k in want if k not in have)
  differ = sorted(k for k in want if k in have and have[k] != want[k])
  if missing or differ:
    raise SystemExit(f"restore_eval: the rebuilt stages are not the ones the files came from "
                     f"(missing: {missing or 'none'}; different: {differ or 'none'}); nothing restored, "
                     f"the evaluation will run from the start")
  dst = os.path.join(workdir, "evaluation.partial")
  if os.path.exists(os.path.join(workdir, "evaluation")) or os.path.exists(dst):
    return f"restore_eval: {workdir} already has an evaluation; nothing restored"
  src = os.path.join(source, "evaluation.partial")
  tmp = dst + ".restore_tmp"
  shutil.rmtree(tmp, ignore_errors=True)
  shutil.copytree(src, tmp)
  os.replace(tmp, dst)
  return f"restore_eval: {len(want)} stage files match; restored {sorted(os.listdir(dst))}"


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
