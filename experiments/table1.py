"""Table 1 of the paper: steady-state statistics over 4 <= t <= 8 s, measured vs printed vs model.

    python experiments/table1.py            # full
    python experiments/table1.py --quick    # shorter simulations (CI)

For every bundled run that maps to a Table 1 cell it computes, from the measured theta(t),
[theta_min, theta_max], RMS (of theta itself) and MAE (mean |theta - theta*|) over
4 <= t <= 8 s (plain sample statistics, as the paper's data README found), puts them next to
the printed values and flags every printed cell that the data contradict (|difference| >
5e-4 deg, i.e. more than the printed rounding) or that is inconsistent by itself (RMS outside
[min, max]). Then it simulates each run with the model of ``experiments/_common.py`` (the
static parameters identified from the bundled runs, the paper's controller with the run's
gains, the robot's ~18 Hz loop, 0.02 deg measurement noise, a one-period command delay) and
gives the same statistics.

Writes experiments/out/table1/{table1.csv, table1.md}.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "closed_loop"
try:
    from experiments import _common as C
except ImportError:  # run as a script: python experiments/table1.py
    sys.path.insert(0, str(HERE.parent))
    from experiments import _common as C

#: The paper's Table 1 cells that have a bundled run: (theta*, gamma, K_d) -> (min, max, RMS, MAE).
PRINTED = {
    (5, 1.0, 10.0): (4.9148, 4.9265, 4.9570, 0.0430),
    (5, 1.0, 0.1): (4.9156, 4.9195, 4.9179, 0.0821),
    (5, 0.01, 1.0): (4.9492, 4.9532, 4.9506, 0.0494),
    (5, 0.1, 1.0): (4.9387, 4.9556, 4.9505, 0.0495),
    (5, 1.0, 1.0): (4.9148, 4.9265, 4.9219, 0.0781),
    (5, 5.0, 1.0): (4.9333, 4.9425, 4.9383, 0.0617),
    (15, 0.1, 1.0): (14.5142, 14.7350, 14.6812, 0.3190),
    (15, 1.0, 1.0): (14.7499, 14.7794, 14.7632, 0.2368),
}

#: Bundled run -> (theta*, gamma, K_d) (shared with regulation.py). The 15-deg run is captioned
#: gamma = 0.1 in the paper, but its statistics equal the gamma = 1 row (data README): it is
#: compared with both.
RUNS = C.RUNS
window_stats = C.window_stats


def flags_for(printed, measured) -> list[str]:
    """Printed Table 1 cells (min, max, RMS, MAE) [deg] that the measured statistics contradict (> 5e-4 deg)."""
    names = ("min", "max", "RMS", "MAE")
    out = [f"{n}: printed {p:.4f}, data {m:.4f}" for n, p, m in zip(names, printed, measured) if abs(p - m) > 5e-4]
    if not (printed[0] <= printed[2] <= printed[1]):
        out.append("printed RMS lies outside its own [min, max]")
    return out


def simulate_runs(keys, quick: bool):
    """Model statistics of each ``(name, (theta*, gamma, K_d))``: the shared model of ``_common.py``.

    Identified plant, the paper's controller, 18 Hz, 0.02 deg noise, one-period delay; one
    vmapped fixed-grid batch. Returns ``({name: stats or None}, fit)``.
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    fit, plant, _ = C.identified_plant()
    keys = list(keys)
    ts, theta, _, ok = C.simulate_runs([k for _, k in keys], 8.0 if quick else 10.0, plant=plant)
    out = {}
    for i, (name, (th, _, _)) in enumerate(keys):
        out[name] = window_stats(ts, np.degrees(theta[i]), th) if ok[i] else None
    return out, fit


def main(argv: list[str] | None = None) -> int:
    """Compute the Table 1 comparison; writes CSV and Markdown into experiments/out/table1/."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(HERE / "out" / "table1"))
    ap.add_argument("--no-sim", action="store_true", help="skip the model simulations")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    measured = {}
    for name, key in RUNS.items():
        with (DATA / name).open() as fh:
            rows = list(csv.reader(fh))
        data = np.array(rows[1:], dtype=float)
        measured[name] = window_stats(data[:, 0], data[:, 1], key[0])
    sim, fit = ({}, None) if args.no_sim else simulate_runs(list(RUNS.items()), args.quick)
    table = []
    for name, key in RUNS.items():
        cells = [key] if key in PRINTED else []
        if key == (15, 0.1, 1.0):
            cells.append((15, 1.0, 1.0))
        if not cells:
            cells = [None]
        for cell in cells:
            printed = PRINTED.get(cell) if cell else None
            flags = flags_for(printed, measured[name]) if printed else ["not in Table 1"]
            table.append(dict(run=name, cell=cell, printed=printed, measured=measured[name],
                              model=sim.get(name), flags=flags))
    with (out / "table1.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "theta_ref_deg", "gamma", "K_d", "source", "min_deg", "max_deg", "rms_deg", "mae_deg", "flags"])
        for r in table:
            th, g, kd = r["cell"] if r["cell"] else RUNS[r["run"]]
            for src in ("printed", "measured", "model"):
                v = r[src]
                if v is None:
                    continue
                w.writerow([r["run"], th, g, kd, src, *[f"{x:.4f}" for x in v], "; ".join(r["flags"]) if src == "printed" else ""])
    md = ["# Table 1: steady-state statistics over 4 <= t <= 8 s (deg)", "",
          "Printed = the paper's Table 1; measured = the bundled run; model = simulated with the identified "
          "static parameters, the paper's controller with the run's gains, 18 Hz, 0.02 deg noise and a one-period "
          "command delay (experiments/_common.py).", "",
          "| run | (theta*, gamma, K_d) | printed [min, max] RMS MAE | measured | model | printed cells the data contradict |",
          "|---|---|---|---|---|---|"]

    def fmt(v):
        return "—" if v is None else f"[{v[0]:.4f}, {v[1]:.4f}] {v[2]:.4f} {v[3]:.4f}"

    n_flag = 0
    for r in table:
        n_flag += bool(r["printed"]) and bool(r["flags"])
        md.append(f"| {r['run']} | {r['cell'] or RUNS[r['run']]} | {fmt(r['printed'])} | {fmt(r['measured'])} | "
                  f"{fmt(r['model'])} | {'; '.join(r['flags']) or 'none'} |")
    md += ["", f"{n_flag} of {sum(bool(r['printed']) for r in table)} printed rows have at least one cell the data contradict."]
    if fit is not None:
        a1, a2, c1, c2 = (float(v) for v in fit.values)
        md += ["", f"Identified static parameters used for the model column (fit_static on the commanded tensions, "
               f"paper's signs, scale c1 fixed): "
               f"alpha1 = {a1:.4g}, alpha2 = {a2:.4g}, c1 = {c1:.4g}, c2 = {c2:.4g}."]
    md += ["", "Where model and robot disagree: the model has no friction, hysteresis or calibration drift. For "
           "gamma >= 1 it settles 0.03-0.2 deg below theta* (the mismatch between the controller's paper parameters "
           "and the fitted plant, over a shaped stiffness ~ gamma) with a noise band of a few 0.01 deg; for gamma = 0.01 "
           "and 0.1 the shaped stiffness is so small that the model is still far from theta* at 8 s, while the robot "
           "sits at 4.95 deg for every gamma (see experiments/regulation.py: the robot's response is already in its "
           "commanded lengths and barely depends on the gains)."]
    (out / "table1.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
