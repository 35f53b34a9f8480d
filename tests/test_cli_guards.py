"""Never stuck, never destructive: every bad input of issue 13 ends quickly with one line, exit 2, no file touched."""

import hashlib
import math
import json
import os
import shutil
import subprocess
import sys
import time

import pytest

import tendon_jax as tj
from tendon_jax._cli_cache import cache_dir
from tendon_jax.cli import main
from tendon_jax.io import PARAMS_FORMAT, robot_to_dict, save_params
from tendon_jax.io._atomic import atomic_write, write_text_atomic

from conftest import DATA

RUN = DATA / "closed_loop" / "regulation_5deg_Kd1_gamma1.csv"


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _setup(tmp_path):
    save_params(tmp_path / "paper.json", tj.Robot.paper())
    d = robot_to_dict(tj.Robot.paper())
    d["alpha2"] = -5.0
    (tmp_path / "alpha2.json").write_text(json.dumps({"format": PARAMS_FORMAT, "robot": d}))
    shutil.copy(RUN, tmp_path / "run.csv")
    (tmp_path / "ctrl.json").write_text("{}")


# (argv with {tmp} for the temporary folder, a phrase the one-line error must contain)
CASES = [
    (["simulate", "--theta-ref", "5", "--gamma", "1e9", "--out", "{tmp}/o.csv"], "gains too high for the rate"),
    (["simulate", "--theta-ref", "5", "--kd", "1e9", "--out", "{tmp}/o.csv"], "gains too high for the rate"),
    (["simulate", "--theta-ref", "90", "--out", "{tmp}/o.csv"], "assignable workspace |theta_ref| < 24.74 deg"),
    (["simulate", "--theta-ref", "40", "--out", "{tmp}/o.csv"], "assignable workspace |theta_ref| < 24.74 deg"),
    (["simulate", "--theta-ref", "5", "--params", "{tmp}/alpha2.json", "--out", "{tmp}/o.csv"], "alpha2 = -5 < 0"),
    (["tune", "--target-stiffness", "0.25", "--theta-ref", "40"], "assignable workspace"),
    (["stiffness", "--theta-ref", "40", "--gamma", "1"], "assignable workspace"),
    (["stiffness", "--theta-ref", "-30", "--gamma", "1"], "assignable workspace |theta_ref| < 24.74 deg"),
    (["sweep", "--gamma", "0.1:10:10000", "--kd", "0.1:10:10000", "--out", "{tmp}/o.csv"], "pass --yes"),
    (["export", "--theta-ref", "5", "--params", "{tmp}/paper.json", "--out", "{tmp}/paper.json"],
     "refusing to overwrite an input"),
    (["identify", "{tmp}/run.csv", "--calibration-dir", str(DATA), "--out", "{tmp}/run.csv"],
     "refusing to overwrite an input"),
    (["replay", "{tmp}/run.csv", "--params", "{tmp}/paper.json", "--out", "{tmp}/paper.json"],
     "refusing to overwrite an input"),
    (["replay", "{tmp}/run.csv", "--params", "{tmp}/paper.json", "--out", "{tmp}/run.csv"],
     "refusing to overwrite an input"),
    (["run", "--controller", "{tmp}/ctrl.json", "--log", "{tmp}/ctrl.json"], "refusing to overwrite an input"),
]


@pytest.mark.parametrize("argv, phrase", CASES, ids=[" ".join(a[:2]) + f" #{i}" for i, (a, _) in enumerate(CASES)])
def test_bad_input_one_line_exit_2_no_file_touched(tmp_path, capsys, argv, phrase):
    _setup(tmp_path)
    before = _digest(tmp_path)
    t0 = time.perf_counter()
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("tendon-jax"), err
    assert phrase in err[0], err[0]
    assert "inf" not in err[0].split("--tau2")[-1] or "--tau2 >=" not in err[0]
    assert _digest(tmp_path) == before  # no input damaged, no output (not even a partial one) written
    # (how long each case takes is measured by benchmarks/bench_cli.py, not asserted: the house
    # rule is no absolute-time asserts on these noisy machines)
    print(f"{' '.join(argv[:2])}: {elapsed:.2f} s")


def test_stiffness_minus_8_still_advises_a_finite_tau2(capsys):
    assert main(["stiffness", "--theta-ref", "-8", "--gamma", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "use --tau2 >= 7.896" in err and "inf" not in err


def test_atomic_write_failure_leaves_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as fh:
            fh.write("partial")
            raise RuntimeError("disk full")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    write_text_atomic(target, "new\n")
    assert target.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


@pytest.mark.parametrize("g1, theta, factor", [(-2.9015, 30.0, "g0 + g1_coef"), (-2.9015, -30.0, "g0 - g1_coef"),
                                               (2.9015, 30.0, "g0 - g1_coef"), (2.9015, -30.0, "g0 + g1_coef")])
def test_workspace_message_names_the_factor_that_reaches_zero(g1, theta, factor):
    # g0 + g1 sin(theta) (cable 1's lever) reaches 0 where g1 sin(theta) < 0, g0 - g1 sin(theta)
    # (cable 2's) where it is > 0: the factor named is the one that is negative there
    import tendon_jax as tj
    from tendon_jax._diagnose import check_workspace

    c = tj.Controller(theta_ref=math.radians(theta), gamma=1.0, K_d=1.0, tau2=0.0, alpha1=8.6, alpha2=0.6,
                      g0=1.2143, g1_coef=g1)
    sign = 1.0 if factor.startswith("g0 +") else -1.0
    assert 1.2143 + sign * g1 * math.sin(math.radians(theta)) < 0  # the premise
    with pytest.raises(ValueError, match=f"{factor.replace('+', '[+]')} sin"):
        check_workspace(c)


def test_cache_dir_environment():
    assert cache_dir({"TENDON_JAX_CACHE": "off"}) is None
    assert cache_dir({"TENDON_JAX_CACHE": "0"}) is None
    assert str(cache_dir({"TENDON_JAX_CACHE": "/x/y"})) == "/x/y"
    assert str(cache_dir({"XDG_CACHE_HOME": "/c"})) == "/c/tendon_jax/jax"
    assert str(cache_dir({})).endswith(os.path.join(".cache", "tendon_jax", "jax"))


def test_traced_programs_are_keyed_on_the_libraries_and_equinox_error_mode(monkeypatch):
    # an artefact traced with another equinox/diffrax/optimistix/lineax, or with equinox's checks
    # returning NaN, must not serve a process that would trace it differently (or asked them to raise)
    import equinox._errors as eqx_errors

    from tendon_jax._cli_cache import _deps_signature

    a = _deps_signature()
    assert all(f"{d}=" in a for d in ("equinox", "diffrax", "optimistix", "lineax", "jaxlib"))
    monkeypatch.setattr(eqx_errors, "EQX_ON_ERROR", "raise" if eqx_errors.EQX_ON_ERROR == "nan" else "nan")
    assert _deps_signature() != a


def test_a_program_two_threads_want_at_once_is_built_once():
    """cached_program: a second thread asking for a program another is still tracing waits for
    it (identify's prewarm thread beside its fit) instead of tracing and compiling it again."""
    import threading
    import time

    import jax.numpy as jnp

    from tendon_jax._cli_cache import cached_program

    traces = []

    def fn(a):
        traces.append(1)  # once per trace
        time.sleep(0.3)  # the second thread arrives while this one traces
        return a["x"] * 2.0

    args = {"x": jnp.arange(3.0)}
    name = f"two_threads_test_{time.time_ns()}"  # a program no earlier run of this test built
    out = []
    threads = [threading.Thread(target=lambda: out.append(cached_program(name, fn, args))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(out) == 2 and len(traces) == 1
    assert jnp.allclose(out[0], out[1]) and jnp.allclose(out[0], args["x"] * 2.0)


def test_quick_compile_switch_and_the_programs_it_covers(monkeypatch):
    from tendon_jax import _cli_cache as cc

    monkeypatch.setattr(cc, "_QUICK_ON", [False])
    monkeypatch.setattr(cc, "_QUICK_REFUSED", [False])
    assert not cc.enable_quick_compile({"TENDON_JAX_QUICK_COMPILE": "off"})
    assert cc.compile_options("kd_batch") == {}
    assert cc.enable_quick_compile({})
    assert cc.compile_options("kd_batch") == cc.QUICK_COMPILE_OPTIONS
    # the heavy programs keep XLA's defaults: a sweep of 10^4 runs and the identification's fit
    assert cc.compile_options("sweep") == {} and cc.compile_options("rig_lm") == {}


def _record_builds(monkeypatch):
    # (program name, whether its first call compiled with the quick options) per program built
    from tendon_jax import _cli_cache as cc

    built = []
    first_call = cc._first_call

    def recording(fn, leaves, options):
        call, out, used = first_call(fn, leaves, options)
        built.append(used)
        return call, out, used

    build = cc._build

    def named(key, base, name, *rest):
        n = len(built)
        out = build(key, base, name, *rest)
        built[n:] = [(name, any(built[n:]))]
        return out

    monkeypatch.setattr(cc, "_first_call", recording)
    monkeypatch.setattr(cc, "_build", named)
    monkeypatch.setattr(cc, "_LOADED", {})  # every program is built in the test, whatever ran before
    return built


def test_an_option_xla_refuses_drops_quick_compile_and_the_program_still_runs(monkeypatch):
    """The options reach XLA (an unknown one is refused by the compiler itself); the program then
    compiles with the defaults, once (a second call neither traces nor builds it again), and so
    does every later one in the process, also after a command turns quick compilation on again."""
    import jax.numpy as jnp

    from tendon_jax import _cli_cache as cc

    name = f"refused_option_test_{time.time_ns()}"
    monkeypatch.setattr(cc, "QUICK_PROGRAMS", cc.QUICK_PROGRAMS | {name})
    monkeypatch.setattr(cc, "QUICK_COMPILE_OPTIONS", {"xla_tendon_jax_no_such_option": True})
    monkeypatch.setattr(cc, "_QUICK_ON", [True])
    monkeypatch.setattr(cc, "_QUICK_REFUSED", [False])
    built = _record_builds(monkeypatch)
    traces = []

    def fn(a):
        traces.append(1)
        return jnp.sin(a["x"]) * 2.0

    for _ in range(2):
        out = cc.cached_program(name, fn, {"x": jnp.arange(3.0)})
        assert jnp.allclose(out, jnp.sin(jnp.arange(3.0)) * 2.0)
    assert built == [(name, False)] and len(traces) == 1
    assert cc._QUICK_ON[0] is False and cc.compile_options(name) == {}
    assert not cc.enable_quick_compile({})  # the refusal sticks


@pytest.mark.parametrize("argv", [
    ["stiffness", "--theta-ref", "8", "--gamma", "1", "--json"],
    ["tune", "--target-stiffness", "0.3", "--theta-ref", "8", "--overshoot", "5", "--settling", "1", "--json"],
])
def test_quick_compiled_programs_answer_what_the_defaults_do(capsys, monkeypatch, argv):
    """The same command with the quick programs compiled with the quick options and with XLA's
    defaults: the same numbers (K_T, gamma to rounding; the tuned K_d and its metrics exactly),
    each program built anew with the options (not the defaults' callable again)."""
    outs, builds = {}, {}
    built = _record_builds(monkeypatch)
    for mode in ("off", "on"):
        monkeypatch.setenv("TENDON_JAX_QUICK_COMPILE", mode)
        del built[:]
        assert main(argv) == 0
        outs[mode] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        builds[mode] = dict(built)
    want = {"stiffness"} if argv[0] == "stiffness" else {"kt_report", "kd_batch"}
    assert all(builds["on"].get(n) is True for n in want), builds  # built with the options, by name
    assert not any(builds["off"].values()), builds
    off, on = outs["off"], outs["on"]
    assert math.isclose(on["K_T_N_per_mm"], off["K_T_N_per_mm"], rel_tol=1e-9)
    if "K_d" in off:
        assert math.isclose(on["gamma"], off["gamma"], rel_tol=1e-9)
        assert on["K_d"] == off["K_d"]
        assert math.isclose(on["overshoot_pct"], off["overshoot_pct"], rel_tol=1e-6, abs_tol=1e-9)
        assert on["settling_time_s"] == off["settling_time_s"]


def test_quick_compiled_runs_equal_the_defaults(tmp_path, capsys, monkeypatch):
    """simulate and replay (one fixed-grid run each) with the quick programs on and off: the
    same theta at every sample (the two code generators differ by rounding only)."""
    import csv

    save_params(tmp_path / "paper.json", tj.Robot.paper())
    cmds = {
        "sim": ["simulate", "--theta-ref", "5", "--duration", "3"],
        "pred": ["replay", str(RUN), "--params", str(tmp_path / "paper.json")],
    }
    built = _record_builds(monkeypatch)
    for mode in ("off", "on"):
        monkeypatch.setenv("TENDON_JAX_QUICK_COMPILE", mode)
        for name, argv in cmds.items():
            assert main(argv + ["--out", str(tmp_path / f"{name}_{mode}.csv")]) == 0
    capsys.readouterr()
    assert ("simulate_fast", True) in built and ("replay_fast", True) in built, built
    assert ("simulate_fast", False) in built and ("replay_fast", False) in built, built
    for name in cmds:
        cols = [[float(r["theta_deg"]) for r in csv.DictReader(open(tmp_path / f"{name}_{m}.csv"))] for m in ("off", "on")]
        assert len(cols[0]) == len(cols[1]) > 10
        assert max(abs(a - b) for a, b in zip(*cols)) < 1e-9, name


def test_quick_compile_options_compile_a_vmapped_diffrax_loop_right():
    """The options compile the library's programs right: the vmapped continuous loop of
    test_simulate.py takes the same steps to the same end. (With ``xla_backend_optimization_level
    = 0`` besides, XLA miscompiled it: one run took 99784 steps to its budget instead of 222.)"""
    import jax
    import jax.numpy as jnp

    from tendon_jax._cli_cache import QUICK_COMPILE_OPTIONS

    robot = tj.Robot.paper()
    cases = [(5, 1.0, 1.0, 0.0), (15, 0.5, 0.1, 2.0), (-8, 5.0, 0.5, 10.0), (10, 2.0, 0.1, 0.0)]
    ctrls = [tj.Controller.for_robot(robot, theta_ref=math.radians(th), gamma=g, K_d=kd, tau2=t2)
             for th, g, kd, t2 in cases]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ctrls)
    ts = jnp.linspace(0.0, 12.0, 61)

    def run(c):
        tr = jax.vmap(lambda ci: tj.simulate_closed_loop(robot, ci, ts, throw=False))(c)
        return tr.theta, tr.num_steps

    th0, n0 = jax.jit(run)(batch)
    th1, n1 = jax.jit(run, compiler_options=QUICK_COMPILE_OPTIONS)(batch)
    # the same steps (rounding may move the step controller by a step or two), the same path
    assert all(abs(int(a) - int(b)) <= 5 for a, b in zip(n0, n1)) and max(map(int, n0)) < 1000
    assert bool(jnp.all(jnp.isfinite(th1))) and float(jnp.max(jnp.abs(th1 - th0))) < 1e-9


def test_lapack_preloaded_without_scipy_linalg_gives_jax_its_kernels():
    """The CLI's start-up loads scipy's Cython LAPACK/BLAS modules alone; jax's solves and
    eigenvalues then run on them (against numpy's), and scipy.linalg still imports afterwards."""
    code = """
import sys
from tendon_jax.cli import preload_scipy_lapack
assert preload_scipy_lapack() and "scipy.linalg" not in sys.modules
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
a = np.array([[4.0, 1.0, 0.5], [2.0, 3.0, 1.0], [0.1, 0.2, 5.0]]); b = np.array([1.0, 2.0, 3.0])
assert np.allclose(np.asarray(jnp.linalg.solve(a, b)), np.linalg.solve(a, b), rtol=1e-13)
assert np.allclose(np.sort_complex(np.asarray(jnp.linalg.eigvals(a))), np.sort_complex(np.linalg.eigvals(a)), rtol=1e-12)
assert np.allclose(np.asarray(jnp.linalg.cholesky(a @ a.T)), np.linalg.cholesky(a @ a.T), rtol=1e-13)
assert "scipy.linalg" not in sys.modules
import scipy.linalg
assert np.allclose(scipy.linalg.solve(a, b), np.linalg.solve(a, b))
assert not preload_scipy_lapack()  # scipy.linalg is loaded now: nothing to do
print("ok")
"""
    p = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, JAX_PLATFORMS="cpu"),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr


def test_cli_fills_and_reuses_the_persistent_cache(tmp_path):
    """Two processes on one cache folder: the first writes whole entries (no temporaries left), the second reads them."""
    env = dict(os.environ, TENDON_JAX_CACHE=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    code = "import sys; from tendon_jax.cli import main; sys.exit(main(sys.argv[1:]))"
    argv = [sys.executable, "-c", code, "stiffness", "--theta-ref", "8", "--gamma", "1", "--json"]
    first = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    entries = sorted((tmp_path / "cache").glob("*-cache"))
    assert entries and not list((tmp_path / "cache").rglob("*.tmp"))
    assert any(p.stat().st_size > 10_000 for p in entries)  # the equilibrium program itself, not just tiny ops
    programs = sorted(p.name for p in (tmp_path / "cache" / "programs").iterdir())
    assert len(programs) == 1 and programs[0].startswith("stiffness-")  # the traced program, kept too
    second = subprocess.run(argv + ["--tau2", "0"], env=dict(env, JAX_LOG_COMPILES="1"),
                            capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert json.loads(second.stdout.strip().splitlines()[-1]) == json.loads(first.stdout.strip().splitlines()[-1])
    assert sorted((tmp_path / "cache").glob("*-cache")) == entries  # nothing new compiled
    assert sorted(p.name for p in (tmp_path / "cache" / "programs").iterdir()) == programs  # nor traced

