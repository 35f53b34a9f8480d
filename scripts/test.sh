#!/usr/bin/env bash
# The test command of the README: installs into .venv if needed, then runs the whole suite
# and the benchmarks in smoke size. pytest's "no tests collected" (exit 5) counts as failure.
#
# Each test file runs in its own pytest process: XLA keeps every program it compiled for the
# life of a process, and a single process over the whole suite (hundreds of programs, the rig
# identification's among them) once died in the compiler (segfault) where each file alone passes.
# Extra arguments go to every pytest run (e.g. -x, -k EXPR).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
failed=0
ran=0
for f in tests/test_*.py; do
  [ -e "$f" ] || continue
  set +e
  .venv/bin/python -m pytest "$f" "$@"
  rc=$?
  set -e
  if [ "$rc" -eq 5 ]; then
    continue  # this file's tests were all deselected by the arguments
  fi
  ran=$((ran + 1))
  if [ "$rc" -ne 0 ]; then
    echo "FAILED: $f (pytest exit $rc)" >&2
    failed=1
  fi
done
if [ "$ran" -eq 0 ]; then
  echo "pytest collected no tests: failing" >&2
  exit 1
fi
[ "$failed" -eq 0 ] || exit 1
for b in benchmarks/bench_*.py; do
  [ -e "$b" ] || continue
  echo "smoke: $b"
  .venv/bin/python "$b" --smoke
done
