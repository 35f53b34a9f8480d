"""Wall time of each ``tendon-jax`` command, cold and warm, beside a scipy/numpy equivalent run here.

Each command runs as a subprocess (what a user waits for: interpreter start, imports, tracing,
compilation, the computation, writing the output): *cold* with a fresh, empty compilation cache
folder (``TENDON_JAX_CACHE``), then *warm*, again with the same folder. The baseline is the same
computation in plain numpy/scipy in this process (a numpy model written independently in
``bench_simulate.NumpyModel``): ``solve_ivp`` (LSODA) of the same 10 s, 20 Hz zero-order-hold run
for ``simulate``, a ``scipy.optimize`` root find and finite-difference stiffness for ``stiffness``,
a Brent search over gamma on that for ``tune``, ten 1.5 s ZOH runs for the K_d part of
``tune --overshoot``. Ratios are command / baseline.

    python benchmarks/bench_cli.py [--smoke] [--json] [--only simulate,stiffness]
    python benchmarks/bench_cli.py --bad-inputs     # issue 13's bad inputs: time, exit status, message

``--bad-inputs`` runs each bad input of issue 13 as a subprocess with a fresh (cold) cache and
prints its wall time, exit status and one-line message, and whether any file in its folder changed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = REPO / "experiments" / "data"
sys.path.insert(0, str(HERE))


def _commands(tmp: Path) -> dict[str, list[str]]:
    run = str(DATA / "closed_loop" / "regulation_5deg_Kd1_gamma1.csv")
    runs = [str(p) for p in sorted((DATA / "closed_loop").glob("*.csv"))]
    return {
        "simulate": ["simulate", "--theta-ref", "5", "--out", str(tmp / "sim.csv")],
        "stiffness": ["stiffness", "--theta-ref", "8", "--gamma", "1", "--json"],
        "tune": ["tune", "--target-stiffness", "0.25", "--theta-ref", "8", "--json"],
        "tune_transient": ["tune", "--target-stiffness", "0.25", "--theta-ref", "8", "--overshoot", "5",
                           "--settling", "1", "--json"],
        "identify": ["identify", *runs, "--out", str(tmp / "params.json")],
        "replay": ["replay", run, "--params", str(tmp / "params.json"), "--out", str(tmp / "pred.csv")],
        # the adaptive core (replay's default before session 30)
        "replay_diffrax": ["replay", run, "--params", str(tmp / "params.json"), "--solver", "diffrax",
                           "--out", str(tmp / "pred_diffrax.csv")],
        "export": ["export", "--theta-ref", "5", "--out", str(tmp / "ctrl.json")],
        "sweep": ["sweep", "--gamma", "0.1:10:4:log", "--kd", "0.1:10:4:log", "--no-progress",
                  "--out", str(tmp / "sweep.csv")],
        # the rig plant from every bundled experiment (the default structure, no comparison)
        "identify_rig": ["identify", *runs, "--stiffness-closed-loop", f"{DATA / 'closedloop_stiffness_vs_gamma_8deg.csv'}:8",
                         "--stiffness-open-loop", str(DATA / "openloop_stiffness_vs_mu.csv"), "--calibration-dir", str(DATA),
                         "--compare", "none", "--out", str(tmp / "rig.json")],
        "stiffness_rig": ["stiffness", "--theta-ref", "8", "--gamma", "1", "--params", str(tmp / "rig.json"), "--json"],
        "tune_transient_rig": ["tune", "--target-stiffness", "0.3", "--theta-ref", "8", "--overshoot", "5", "--settling",
                               "3", "--params", str(tmp / "rig.json"), "--json"],
        # where no drive offset holds the rig (3 deg): K_T where the model's own loop settles
        "stiffness_rig_3deg": ["stiffness", "--theta-ref", "3", "--gamma", "1", "--params", str(tmp / "rig.json"), "--json"],
        "simulate_rig": ["simulate", "--theta-ref", "5", "--params", str(tmp / "rig.json"), "--out", str(tmp / "sim_rig.csv")],
        "replay_rig": ["replay", run, "--params", str(tmp / "rig.json"), "--out", str(tmp / "pred_rig.csv")],
        "sweep_rig": ["sweep", "--gamma", "0.1:10:4:log", "--kd", "0.1:10:4:log", "--theta-ref", "5", "--rate", "18", "--no-progress",
                      "--params", str(tmp / "rig.json"), "--out", str(tmp / "sweep_rig.csv")],
    }

#: the commands that read identify_rig's params file
RIG_READERS = ("stiffness_rig", "tune_transient_rig", "stiffness_rig_3deg", "simulate_rig", "replay_rig", "sweep_rig")


#: what the ``tendon-jax`` console script runs
_ENTRY = "import sys; from tendon_jax.cli import main; sys.exit(main(sys.argv[1:]))"


def _time_cli(args: list[str], cache: Path) -> tuple[float, int, str]:
    env = dict(os.environ, TENDON_JAX_CACHE=str(cache), JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _ENTRY, *args], env=env, capture_output=True, text=True,
                       timeout=600)
    return time.perf_counter() - t0, p.returncode, (p.stderr.strip().splitlines() or [""])[-1]


# ---------------------------------------------------------------------------------
# scipy / numpy equivalents
# ---------------------------------------------------------------------------------


def _paper(theta_deg, gamma=1.0, kd=1.0):
    import tendon_jax as tj

    robot = tj.Robot.paper()
    return robot, tj.Controller.for_robot(robot, theta_ref=math.radians(theta_deg), gamma=gamma, K_d=kd)


def scipy_zoh_run(model, duration=10.0, rate=20.0, rtol=1e-6, atol=1e-9):
    """The sampled-data loop in scipy: per period, LSODA on the plant with the held tensions."""
    from scipy.integrate import solve_ivp

    n = model.n
    y = np.zeros(2 * n)
    h = 1.0 / rate
    law, rhs = model.law, model.rhs
    for _ in range(int(round(duration * rate))):
        q, p = y[:n], y[n:]
        u = law(q, np.linalg.solve(model.mass(q), p))
        model.law = lambda qq, vv, u=u: u
        sol = solve_ivp(rhs, (0.0, h), y, method="LSODA", rtol=rtol, atol=atol)
        model.law = law
        y = sol.y[:, -1]
    return y


def _static_force(model, q):
    # closed-loop static balance of the numpy model: -grad U + G u(q, 0)
    u = model.law(q, np.zeros_like(q))
    G = np.stack([model.g1c * np.sin(q) + model.g0, model.g1c * np.sin(q) - model.g0], axis=1)
    return -(model.a1 * np.sin(q.sum()) + model.a2 * q) + G @ u


def scipy_stiffness(model, theta):
    """Equilibrium by scipy.optimize.root, K by central differences, K_T = 1 / (d^T J K^-1 J^T d)."""
    from scipy.optimize import root

    n = model.n
    q = root(lambda q: _static_force(model, q), np.full(n, theta), tol=1e-12).x
    e = 1e-6
    K = -np.stack([(_static_force(model, q + e * np.eye(n)[i]) - _static_force(model, q - e * np.eye(n)[i])) / (2 * e)
                   for i in range(n)], axis=1)
    phi = np.cumsum(q)
    J = np.zeros((2, n))
    for k in range(n):  # tip Jacobian: d tip / d q_k = sum_{j >= k} l_j (-sin phi_j, cos phi_j)
        J[0, k] = -np.sum(model.l[k:] * np.sin(phi[k:]))
        J[1, k] = np.sum(model.l[k:] * np.cos(phi[k:]))
    d = np.array([-np.sin(phi[-1]), np.cos(phi[-1])])
    return 1.0 / (d @ J @ np.linalg.solve(K, J.T @ d))


def _baselines(names, smoke):
    from bench_simulate import NumpyModel
    from scipy.optimize import brentq

    out = {}

    def timed(fn):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    if "simulate" in names:
        r, c = _paper(5.0)
        out["simulate"] = ("scipy solve_ivp LSODA, 10 s at 20 Hz", timed(lambda: scipy_zoh_run(NumpyModel(r, c))))
    if "stiffness" in names or "tune" in names or "tune_transient" in names:  # tune_transient adds to tune
        r, c = _paper(8.0)
        out["stiffness"] = ("scipy root + finite differences", timed(lambda: scipy_stiffness(NumpyModel(r, c), c.theta_ref)))

        def tune():
            def f(lg):
                rr, cc = _paper(8.0, gamma=math.exp(lg))
                return scipy_stiffness(NumpyModel(rr, cc), cc.theta_ref) - 250.0
            return brentq(f, math.log(1.0), math.log(100.0), xtol=1e-6)

        out["tune"] = ("scipy brentq over gamma", timed(tune))
    if "tune_transient" in names and not smoke:
        def kd_grid():
            for kd in np.logspace(-2, 1, 10):
                rr, cc = _paper(8.0, gamma=7.93, kd=float(kd))
                scipy_zoh_run(NumpyModel(rr, cc), duration=1.5, rtol=1e-5, atol=1e-8)
        out["tune_transient"] = ("tune's brentq + 10 scipy ZOH runs of 1.5 s", out["tune"][1] + timed(kd_grid))
    return out


def bad_inputs() -> int:
    """Run issue 13's bad inputs cold; print time, exit status, message; 1 if any is not a clean exit 2."""
    import hashlib
    import shutil

    import tendon_jax as tj
    from tendon_jax.io import PARAMS_FORMAT, robot_to_dict, save_params

    worst = 0
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        save_params(tmp / "paper.json", tj.Robot.paper())
        d = robot_to_dict(tj.Robot.paper())
        d["alpha2"] = -5.0
        (tmp / "alpha2.json").write_text(json.dumps({"format": PARAMS_FORMAT, "robot": d}))
        shutil.copy(DATA / "closed_loop" / "regulation_5deg_Kd1_gamma1.csv", tmp / "run.csv")
        (tmp / "ctrl.json").write_text("{}")
        o = str(tmp / "o.csv")
        cases = [
            ["simulate", "--theta-ref", "5", "--gamma", "1e9", "--out", o],
            ["simulate", "--theta-ref", "5", "--kd", "1e9", "--out", o],
            ["simulate", "--theta-ref", "90", "--out", o],
            ["simulate", "--theta-ref", "5", "--params", str(tmp / "alpha2.json"), "--out", o],
            ["simulate", "--theta-ref", "40", "--out", o],
            ["tune", "--target-stiffness", "0.25", "--theta-ref", "40"],
            ["stiffness", "--theta-ref", "40", "--gamma", "1"],
            ["stiffness", "--theta-ref", "-30", "--gamma", "1"],
            ["sweep", "--gamma", "0.1:10:10000", "--kd", "0.1:10:10000", "--out", o],
            ["export", "--theta-ref", "5", "--params", str(tmp / "paper.json"), "--out", str(tmp / "paper.json")],
            ["identify", str(tmp / "run.csv"), "--out", str(tmp / "run.csv")],
            ["replay", str(tmp / "run.csv"), "--params", str(tmp / "paper.json"), "--out", str(tmp / "paper.json")],
            ["run", "--controller", str(tmp / "ctrl.json"), "--log", str(tmp / "ctrl.json")],
        ]

        def digest():
            return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp.iterdir() if p.is_file()}

        for i, argv in enumerate(cases):
            before = digest()
            wall, rc, msg = _time_cli(argv, tmp / f"cache_{i}")
            touched = digest() != before
            ok = rc == 2 and msg.startswith("tendon-jax") and not touched and wall <= 15.0
            worst = max(worst, 0 if ok else 1)
            shown = " ".join(a.replace(str(tmp) + "/", "") for a in argv)
            print(f"{wall:6.2f} s  rc {rc}  {'files unchanged' if not touched else 'FILES CHANGED'}  "
                  f"tendon-jax {shown}\n          {msg}", flush=True)
    return worst


def main(argv=None) -> int:
    """Print cold/warm wall times per command and the ratio to the scipy equivalent."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="simulate and stiffness only (CI; well under a minute)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--only", default=None, help="comma-separated command names")
    ap.add_argument("--bad-inputs", action="store_true", help="time issue 13's bad inputs instead")
    a = ap.parse_args(argv)
    if a.bad_inputs:
        return bad_inputs()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        cmds = _commands(tmp)
        names = ["simulate", "stiffness"] if a.smoke else list(cmds)
        if a.only:
            names = [s.strip() for s in a.only.split(",")]
            unknown = [s for s in names if s not in cmds]
            if unknown:
                ap.error(f"--only: unknown {unknown}; known {list(cmds)}")
        for r in ("replay", "replay_diffrax"):  # they read identify's params file
            if r in names and "identify" not in names:
                names.insert(names.index(r), "identify")
        for rig_cmd in RIG_READERS:  # they read identify_rig's params file
            if rig_cmd in names and "identify_rig" not in names:
                names.insert(names.index(rig_cmd), "identify_rig")
        base = _baselines(names, a.smoke)
        rows = []
        print(f"{'command':18s} {'cold [s]':>9s} {'warm [s]':>9s}  {'baseline':>9s}  ratio cold/warm  (baseline)")
        for name in names:
            cache = tmp / f"cache_{name}"
            cold, rc1, err1 = _time_cli(cmds[name], cache)
            warm, rc2, err2 = _time_cli(cmds[name], cache)
            b_what, b_s = base.get(name, ("", float("nan")))
            row = {"command": name, "argv": cmds[name], "cold_s": cold, "warm_s": warm, "rc": [rc1, rc2],
                   "baseline": b_what, "baseline_s": b_s}
            rows.append(row)
            ratio = f"{cold / b_s:8.0f}x / {warm / b_s:6.0f}x" if math.isfinite(b_s) else f"{'-':>8s}   {'-':>6s} "
            bs = f"{b_s:9.3f}" if math.isfinite(b_s) else f"{'-':>9s}"
            print(f"{name:18s} {cold:9.2f} {warm:9.2f}  {bs}  {ratio}  ({b_what or 'no scipy equivalent'})"
                  + ("" if rc1 == rc2 == 0 else f"  FAILED rc {rc1}/{rc2}: {err1 or err2}"), flush=True)
        if a.json:
            print(json.dumps({"rows": rows, "cpus": os.cpu_count()}))
        return 0 if all(r["rc"] == [0, 0] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
