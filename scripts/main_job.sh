#!/usr/bin/env bash
# The main job of the README: installs into .venv if needed, then runs the end-to-end
# pipeline on the bundled data and writes its report into out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
.venv/bin/python -m experiments.main_job "$@"
