#!/usr/bin/env bash
# The test command of the README: installs into .venv if needed, then runs the whole suite
# and the benchmarks in smoke size. pytest's "no tests collected" (exit 5) counts as failure.
#
# Each test file runs in its own pytest process: XLA keeps every program it compiled for the
# life of a process, and a single process over the whole suite (hundreds of programs, the rig
# identification's among them) once died in the compiler (segfault) where each file alone passes.
# Extra arguments go to every pytest run (e.g. -x, -k EXPR).
#
# Speed (issue 13): the files (but the few run alone at the end, see `alone` below) run
# TENDON_JAX_TEST_JOBS at a time (default: the number of CPU cores, at most 2; 1 runs them
# one after the other), the slowest first, each file's output
# printed whole when it ends. XLA compiles on one thread, and most of the suite's time is
# compiling, so two processes on two cores take about half the wall time (each file peaks
# below 2 GB). Every process of one run shares one persistent compilation cache (a fresh
# temporary folder, removed at the end; TENDON_JAX_TEST_CACHE=DIR keeps one, =off disables
# it), see tests/conftest.py.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_venv.sh
export JAX_PLATFORMS=${JAX_PLATFORMS:-cpu}
ncpu=$(getconf _NPROCESSORS_ONLN 2>/dev/null || echo 1)
jobs=${TENDON_JAX_TEST_JOBS:-$((ncpu < 2 ? ncpu : 2))}
[ "$jobs" -ge 1 ] || jobs=1
logs=$(mktemp -d)
if [ -z "${TENDON_JAX_TEST_CACHE:-}" ]; then
  export TENDON_JAX_TEST_CACHE="$logs/jax-cache"
fi
trap 'rm -rf "$logs"' EXIT

# The slowest files first (measured, 2 cores), so that no long file starts last; the rest in
# name order. A file missing from the list still runs; a listed file that is gone is skipped.
slow_first=(test_simulate test_experiments test_fast_exp test_fast_run test_tune test_cli_rig test_fast
            test_rig_identify test_identify test_contact test_sweep test_rig test_rig_sim test_cli_device
            test_stiffness)
# Files whose simulated devices must answer inside the vendors' SDK timeouts (the Dynamixel
# SDK waits ~20 ms for a status packet at latency timer 8): they run alone, after the others.
# The simulator stands in for hardware that answers in microseconds on its own MCU; sharing the
# two cores with another pytest process once delayed a reply past the SDK's timeout ("There is
# no status packet!" in test_protocol_dynamixel.py, 1 suite run in ~6, at real-time priority).
alone=(test_protocol_dynamixel test_protocol_ndi test_rig_faults)
files=()
for n in "${slow_first[@]}"; do
  [ -e "tests/$n.py" ] && files+=("tests/$n.py")
done
for f in tests/test_*.py; do
  [ -e "$f" ] || continue
  b=$(basename "$f" .py)
  case " ${alone[*]} " in *" $b "*) continue ;; esac
  case " ${files[*]} " in *" $f "*) ;; *) files+=("$f") ;; esac
done
n_parallel=${#files[@]}
for n in "${alone[@]}"; do
  [ -e "tests/$n.py" ] && files+=("tests/$n.py")
done

run_one() {  # file index -> writes $logs/<i>.out and $logs/<i>.rc
  local i=$1 f=${files[$1]} rc
  set +e
  .venv/bin/python -m pytest "$f" "${@:2}" >"$logs/$i.out" 2>&1
  rc=$?
  if [ "$rc" -ne 0 ] && [ "$rc" -ne 5 ] && [ "$i" -ge "$n_parallel" ]; then
    # A real-time file (simulated devices at the real devices' rates, the vendors' SDK timeouts)
    # that failed gets one more run, both printed: on a shared 2-core machine a scheduling stall
    # now and then delays a reply past an SDK timeout (session 9: 1 run in 2-3 of
    # test_rig_faults.py had one such failure, a different test each time, and passed alone).
    # A real fault fails twice.
    { echo "--- $f failed (pytest exit $rc); running it once more (real-time file, see scripts/test.sh)"; } >>"$logs/$i.out"
    .venv/bin/python -m pytest "$f" "${@:2}" >>"$logs/$i.out" 2>&1
    rc=$?
  fi
  echo $rc >"$logs/$i.rc"
  set -e
}

failed=0
ran=0
report() {  # print a finished file's output, count it
  local i=$1 f=${files[$1]} rc
  rc=$(cat "$logs/$i.rc")
  echo "=== $f"
  cat "$logs/$i.out"
  if [ "$rc" -eq 5 ]; then
    return  # this file's tests were all deselected by the arguments
  fi
  ran=$((ran + 1))
  if [ "$rc" -ne 0 ]; then
    echo "FAILED: $f (pytest exit $rc)" >&2
    failed=1
  fi
}

pytest_start=$SECONDS
declare -A pid_of=()
next=0
while [ "$next" -lt "${#files[@]}" ] || [ "${#pid_of[@]}" -gt 0 ]; do
  # the parallel files $jobs at a time; past them, one at a time, once all others have finished
  while [ "$next" -lt "${#files[@]}" ]; do
    if [ "$next" -lt "$n_parallel" ]; then
      [ "${#pid_of[@]}" -lt "$jobs" ] || break
    else
      [ "${#pid_of[@]}" -eq 0 ] || break
    fi
    run_one "$next" "$@" &
    pid_of[$next]=$!
    next=$((next + 1))
  done
  wait -n || true
  for i in "${!pid_of[@]}"; do
    if [ -e "$logs/$i.rc" ]; then
      wait "${pid_of[$i]}" 2>/dev/null || true
      unset "pid_of[$i]"
      report "$i"
    fi
  done
done

echo "pytest: ${#files[@]} files in $((SECONDS - pytest_start)) s wall ($jobs at a time; the last ${#alone[@]} alone)"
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
