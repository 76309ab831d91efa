"""Collects every finished stage's stage.json of a work directory into one JSON (device scripts).

  python3 -m benchmarks.stages_json <workdir> <out.json>
"""
import glob
import json
import os
import sys


def main(workdir: str, out: str) -> None:
  stages = {os.path.basename(os.path.dirname(p)): json.load(open(p))
            for p in glob.glob(os.path.join(workdir, "*", "stage.json"))}
  with open(out, "w") as f:
    json.dump(stages, f, indent=1)


if __name__ == "__main__":
  main(*sys.argv[1:])
