#!/usr/bin/env bash
# Set up everything on a fresh machine: a virtual environment in .venv with the package, its
# test and docs tools, a CPU build of torch, and Debian's chromium for the browser tests. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ ! -x /usr/bin/chromium ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
fi
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch first and pinned: a plain requirement can pull a multi-GB CUDA build.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[test,docs]"
# Compile the numba kernels (the filter's step for the built-in systems, the filter-aware update's
# projection) into their on-disk cache now (about 45 s once), so that the first dashboard run or
# test process loads them in about a second instead of compiling them.
.venv/bin/python -m sacclf_core.precompile
