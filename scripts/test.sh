#!/usr/bin/env bash
# The test command of the README: installs into .venv if needed, then runs the whole suite
# and the benchmarks in smoke size. pytest's "no tests collected" (exit 5) counts as failure.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
set +e
.venv/bin/python -m pytest tests "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
[ "$rc" -eq 0 ] || exit "$rc"
for b in benchmarks/bench_*.py; do
  [ -e "$b" ] || continue
  echo "smoke: $b"
  .venv/bin/python "$b" --smoke
done
