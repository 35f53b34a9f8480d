"""The main job: the whole user story on bundled data and the simulated robot, with a report.

Run it with ``bash scripts/main_job.sh`` (or ``python -m experiments.main_job``).
Each step is the library's own command line, run in-process, so the report shows
exactly what a user would type and see:

1. identify alpha1, alpha2, g0, g1 from the bundled closed-loop runs (static, with
   uncertainty) -> params.json;
2. replay a measured run through the identified model (open loop from its recorded
   cable lengths) -> RMSE and steady-state error;
3. tune gamma for a tip-stiffness spec at theta* = 8 deg (and K_d for a transient spec);
4. simulate the tuned closed loop at the robot's 20 Hz with noise, and check the tip
   stiffness by a small transverse tip force;
5. a small gain sweep (one vmapped batch) with per-run metrics;
6. run the exported controller in the hardware loop against the simulated robot;
7. write report.md (with every command, its output and the plots).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"


class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()


def run_cli(argv: list[str], log: list, refusal_ok: bool = False) -> tuple[int, str]:
    """Run ``tendon-jax argv`` in-process, echoing its output; record it for the report.

    ``refusal_ok``: exit 2 (a refused request, e.g. an unreachable stiffness target) is an
    answer to report, not a failed step."""
    from tendon_jax.cli import main

    buf = io.StringIO()
    t0 = time.perf_counter()
    print(f"$ tendon-jax {shlex.join(argv)}", flush=True)
    with contextlib.redirect_stdout(_Tee(sys.stdout, buf)), contextlib.redirect_stderr(_Tee(sys.stderr, buf)):
        rc = main(argv)
    dt = time.perf_counter() - t0
    log.append({"argv": argv, "rc": rc, "output": buf.getvalue(), "seconds": dt})
    if rc != 0 and not (refusal_ok and rc == 2):
        raise RuntimeError(f"step failed (exit {rc}): tendon-jax {shlex.join(argv)}")
    return rc, buf.getvalue()


def last_json(text: str) -> dict:
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            return json.loads(line)
    raise ValueError("no JSON line in the output")


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def tip_stiffness_from_runs(free: Path, pushed: Path, force: np.ndarray) -> float:
    """Measured K_T [N/mm] from two simulated runs: tip displacement along the force."""
    h0, d0 = read_csv(free)
    h1, d1 = read_csv(pushed)
    ix, iy = h0.index("tip_x_mm"), h0.index("tip_y_mm")
    disp = np.array([d1[-1, ix] - d0[-1, ix], d1[-1, iy] - d0[-1, iy]])
    direction = force / np.linalg.norm(force)
    return float(np.linalg.norm(force) / (disp @ direction))


def main(argv: list[str] | None = None) -> int:
    """Run the main job; ``--quick`` for a short version (CI), ``--out DIR`` for the output folder."""
    ap = argparse.ArgumentParser(prog="python -m experiments.main_job", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out", help="output folder (default out/)")
    ap.add_argument("--quick", action="store_true", help="shorter runs and no K_d tuning (used in CI)")
    ap.add_argument("--target-stiffness", type=float, default=0.2, help="tip-stiffness spec [N/mm] (default 0.2)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log: list = []
    t_start = time.perf_counter()
    runs = sorted(str(p) for p in (DATA / "closed_loop").glob("*.csv"))
    if not runs:
        raise SystemExit(f"no bundled runs in {DATA / 'closed_loop'}")
    params = str(out / "params.json")
    rig_params = str(out / "rig_params.json")
    steps = 8

    def step(i, msg):
        print(f"\n[main-job] {i}/{steps} {msg}", flush=True)

    step(1, "identify the robot's static parameters from the bundled runs")
    run_cli(["identify", *runs, "--method", "static", "--out", params], log)

    step(2, "replay a measured run through the identified model")
    replay_run = str(DATA / "closed_loop" / "regulation_5deg_Kd1_gamma1.csv")
    _, rep_out = run_cli(["replay", replay_run, "--params", params, "--out", str(out / "replay.csv"),
                          "--plot", str(out / "replay.png")], log)

    step(3, f"tune gamma for K_T = {args.target_stiffness} N/mm at theta* = 8 deg"
         + ("" if args.quick else ", and K_d for overshoot <= 5 %, settling <= 1 s"))
    tune_argv = ["tune", "--target-stiffness", str(args.target_stiffness), "--theta-ref", "8",
                 "--params", params, "--json"]
    if not args.quick:
        tune_argv += ["--overshoot", "5", "--settling", "1.0"]
    _, tune_out = run_cli(tune_argv, log)
    tuned = last_json(tune_out)
    gamma, kd = tuned["gamma"], tuned["K_d"]

    step(4, "identify the rig plant (length-driven elastic cables) from every experiment, and tune gamma on it")
    run_cli(["identify", *runs, "--stiffness-closed-loop", f"{DATA / 'closedloop_stiffness_vs_gamma_8deg.csv'}:8",
             "--stiffness-open-loop", str(DATA / "openloop_stiffness_vs_mu.csv"), "--calibration-dir", str(DATA),
             "--compare", "none" if args.quick else "standard", "--out", rig_params], log)
    # --law paper: the law as written, which is what this job exports and runs (the rig's own
    # experiments ran it with a position gain: --law as-run, the default, predicts those)
    rc, rig_tune_out = run_cli(["tune", "--target-stiffness", str(args.target_stiffness), "--theta-ref", "8",
                                "--params", rig_params, "--law", "paper", "--json"], log, refusal_ok=True)
    rig_tuned = last_json(rig_tune_out) if rc == 0 else {"refused": rig_tune_out.strip().splitlines()[-1]}
    _, rig_k_out = run_cli(["stiffness", "--theta-ref", "8", "--gamma", repr(gamma), "--params", rig_params,
                            "--law", "paper", "--json"], log)
    rig_tuned["K_T_at_tension_gamma_N_per_mm"] = last_json(rig_k_out)["K_T_N_per_mm"]
    rig_tuned["closed_loop_as_run"] = json.loads(Path(rig_params).read_text())["meta"].get("closed_loop_as_run")
    run_cli(["replay", replay_run, "--params", rig_params, "--out", str(out / "rig_replay.csv"),
             "--plot", str(out / "rig_replay.png")], log)

    step(5, "simulate the tuned closed loop (20 Hz, noise) and measure its tip stiffness")
    dur = "4" if args.quick else "10"
    run_cli(["simulate", "--theta-ref", "8", "--gamma", repr(gamma), "--kd", repr(kd), "--params", params,
             "--duration", dur, "--noise", "0.02", "--out", str(out / "tuned_20Hz.csv"),
             "--plot", str(out / "tuned_20Hz.png")], log)
    th = np.radians(8 * 6)  # tip angle at theta* = 8 deg on 6 links
    force = 0.005 * np.array([-np.sin(th), np.cos(th)])  # 5 mN, perpendicular to the tip tangent
    common = ["--theta-ref", "8", "--gamma", repr(gamma), "--kd", repr(kd), "--params", params,
              "--rate", "0", "--duration", "3", "--dt-save", "0.5"]
    run_cli(["simulate", *common, "--out", str(out / "stiff_free.csv")], log)
    run_cli(["simulate", *common, "--tip-force", repr(float(force[0])), repr(float(force[1])),
             "--out", str(out / "stiff_pushed.csv")], log)
    k_meas = tip_stiffness_from_runs(out / "stiff_free.csv", out / "stiff_pushed.csv", force)

    step(6, "a small gain sweep")
    sweep_ok = True
    try:
        n = "4" if args.quick else "8"
        run_cli(["sweep", "--gamma", f"0.1:10:{n}", "--log", "--kd", f"0.1:10:{n}", "--theta-ref", "5",
                 "--params", params, "--duration", "6", "--out", str(out / "sweep.csv"),
                 "--plot", str(out / "sweep.png")], log)
    except (RuntimeError, SystemExit) as e:  # the sweep command may be absent in older checkouts
        sweep_ok = False
        print(f"[main-job] sweep skipped: {e}")

    step(7, "run the exported controller in the hardware loop against the simulated robot")
    run_cli(["run", "--device", "sim", "--fast", "--params", params, "--theta-ref", "8",
             "--gamma", repr(gamma), "--kd", repr(min(kd, 0.1)), "--rate", "20",
             "--duration", "4" if args.quick else "10", "--noise", "0.02", "--log", str(out / "loop.csv")], log)

    step(8, "write the report")
    total = time.perf_counter() - t_start
    write_report(out, log, tuned, k_meas, args.target_stiffness, sweep_ok, total, rig_tuned)
    print(f"\n[main-job] done in {total:.0f} s: {out / 'report.md'}")
    return 0


def write_report(out: Path, log: list, tuned: dict, k_meas: float, target: float, sweep_ok: bool, total: float,
                 rig_tuned: dict | None = None) -> None:
    lines = ["# tendon_jax main job report", "",
             "Every step is a `tendon-jax` command run in-process on the bundled data "
             "(`experiments/data/`, the paper's measured runs) and on the simulated robot.", ""]
    lines += ["## Summary", "",
              f"- tuned gains for K_T = {target} N/mm at theta* = 8 deg: gamma = {tuned['gamma']:.5g} N m/rad, "
              f"K_d = {tuned['K_d']:.4g} N m s/rad (model K_T {tuned['K_T_N_per_mm']:.5g} N/mm, feasible: {tuned['feasible']})",
              f"- tip stiffness measured in simulation (5 mN transverse push): **{k_meas:.5g} N/mm** "
              f"({100 * (k_meas / target - 1):+.2f} % from the spec)",
              f"- total time {total:.0f} s", ""]
    if rig_tuned is not None and "refused" in rig_tuned:
        lines.insert(-2, f"- on the **rig plant** (identified from every experiment; the law as written, which this "
                         f"job exports): the target is refused: "
                         f"{rig_tuned['refused']}; the tension-input model's gamma above gives K_T = "
                         f"{rig_tuned['K_T_at_tension_gamma_N_per_mm']:.3g} N/mm on the rig plant")
    elif rig_tuned is not None:
        lines.insert(-2, f"- on the **rig plant** (identified from every experiment; the model that predicts the "
                         f"real robot's stiffness; the law as written, which this job exports): gamma = {rig_tuned['gamma']:.5g} N m/rad for K_T = {target} N/mm "
                         f"(reachable [{rig_tuned['reachable_N_per_mm'][0]:.3g}, {rig_tuned['reachable_N_per_mm'][1]:.3g}] "
                         f"N/mm); the tension-input model's gamma above gives K_T = "
                         f"{rig_tuned['K_T_at_tension_gamma_N_per_mm']:.3g} N/mm on the rig plant")
    if rig_tuned is not None:
        for note in rig_tuned.get("extrapolation") or []:
            lines.insert(-2, f"  - extrapolation: {note}")
        chk = rig_tuned.get("closed_loop_as_run")
        if chk and chk.get("runs"):
            from tendon_jax._rig_identify import step_metrics_summary

            lines.insert(-2, f"- the rig model's closed loops simulated as each run ran (identify's check): "
                             f"{chk['settled']} of {chk['of']} settle like the robot; {step_metrics_summary(chk)}: its "
                             "statics and stiffness are what it predicts, its transients not yet")
    pics = ["replay.png", "rig_replay.png", "tuned_20Hz.png"] + (["sweep.png"] if sweep_ok else [])
    for p in pics:
        if (out / p).exists():
            lines += [f"![{p}]({p})", ""]
    lines += ["## Steps", ""]
    for i, entry in enumerate(log, 1):
        lines += [f"### {i}. `tendon-jax {shlex.join(entry['argv'])}` ({entry['seconds']:.1f} s)", "", "```",
                  entry["output"].rstrip()[-4000:], "```", ""]
    (out / "report.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
