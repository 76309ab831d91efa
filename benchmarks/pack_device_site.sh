#!/usr/bin/env bash
# Run on a machine with pip and network access (not on the GPU machine): packs the project's
# dependencies for the GPU machine's Python 3.12 into .whl/site312.tar.xz (about 42 MB, against
# about 77 MiB of plain wheels): they are installed here into a target folder for CPython 3.12 /
# manylinux x86_64, stripped of what the project never imports (MuJoCo's studio and filament
# renderer, MJX's test models, matplotlib's sample data and tests), and packed.
# The GPU machine's Python is assumed to have jax, jaxlib, numpy, scipy, ml_dtypes, opt_einsum and
# typing_extensions already (as a JAX image does); viewer, server and test-only packages are left out.
#   bash benchmarks/pack_device_site.sh   (versions: those of the local .venv)
set -eu
pkgs=$(python3 -m pip freeze | grep -v -i -E '^(#|-e|ppguide|jax==|jaxlib==|numpy==|scipy==|ml_dtypes==|opt_einsum==|typing_extensions==|pytest==|pluggy==|cosmic_ray==|yattag==|iniconfig==|uvloop==|PyOpenGL==|glfw==|tensorboardX==|rich==|markdown-it-py==|mdurl==|Pygments==|Flask==|flask-cors==|Werkzeug==|Jinja2==|MarkupSafe==|itsdangerous==|blinker==|click==|websockets==|prometheus_client==|fsspec==|tzdata==)')
plat="--python-version 3.12 --implementation cp --only-binary=:all: --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform manylinux_2_5_x86_64 --platform manylinux_2_12_x86_64 --platform manylinux2010_x86_64"
tmp=$(mktemp -d)
python3 -m pip download -q --no-deps $plat -d "$tmp/wheels" $pkgs
python3 -m pip install -q --no-index --no-deps --no-compile --target "$tmp/site" $plat "$tmp"/wheels/*.whl
cd "$tmp/site"
rm -rf mujoco/experimental mujoco/_render_filament* mujoco/mjx/test_data mujoco/mjx/integration_test \
  matplotlib/mpl-data/sample_data matplotlib/tests
find . -name __pycache__ -prune -exec rm -rf {} +
cd - >/dev/null
mkdir -p .whl
tar cf - -C "$tmp/site" . | xz -6 -T2 >.whl/site312.tar.xz
rm -rf "$tmp"
ls -la .whl/site312.tar.xz
