#!/usr/bin/env bash
# Sourced by the GPU scripts: puts the project's Python dependencies that the machine's Python
# lacks on PYTHONPATH, from .whl/ (copied with the repository). Either a pruned, pre-installed site
# packed by benchmarks/pack_device_site.sh (.whl/site312.tar.xz, about 42 MB) or plain wheels
# (.whl/*.whl). Installed once into workdir_site/ and reused by later commands on the same machine.
if [ ! -d workdir_site/flax ]; then
  mkdir -p workdir_site
  if [ -f .whl/site312.tar.xz ]; then
    tar xJf .whl/site312.tar.xz -C workdir_site || exit 1
  else
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target workdir_site .whl/*.whl || exit 1
  fi
fi
export PYTHONPATH=$PWD/workdir_site:$PWD PYTHONUNBUFFERED=1
