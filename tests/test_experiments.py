"""Experiments on the paper's data that need no simulation: Table 1 against the measured runs."""

import numpy as np

from conftest import DATA
from experiments import table1


def _stats(name):
    data = np.genfromtxt(DATA / "closed_loop" / name, delimiter=",", skip_header=1)
    return table1.window_stats(data[:, 0], data[:, 1], table1.RUNS[name][0])


def test_table1_cells_reproduced_from_the_runs():
    """Five printed 5-deg rows equal the plain statistics of the runs over 4 <= t <= 8 s."""
    for name in ("regulation_5deg_Kd0p1_gamma1.csv", "regulation_5deg_Kd1_gamma0p1.csv",
                 "regulation_5deg_Kd1_gamma1.csv", "regulation_5deg_Kd1_gamma5.csv"):
        printed = table1.PRINTED[table1.RUNS[name]]
        assert table1.flags_for(printed, _stats(name)) == [], name


def test_table1_errata_are_flagged():
    # (gamma = 1, K_d = 10): [min, max] copied from the K_d = 1 cell, RMS outside its own range.
    flags = table1.flags_for(table1.PRINTED[(5, 1.0, 10.0)], _stats("regulation_5deg_Kd10_gamma1.csv"))
    assert any(f.startswith("min") for f in flags) and "printed RMS lies outside its own [min, max]" in flags
    # The 15-deg run is captioned gamma = 0.1 but its statistics are the gamma = 1 row.
    s15 = _stats("regulation_15deg_Kd1_gamma0p1.csv")
    assert table1.flags_for(table1.PRINTED[(15, 1.0, 1.0)], s15) == []
    assert len(table1.flags_for(table1.PRINTED[(15, 0.1, 1.0)], s15)) == 4


def test_table1_script_writes_its_outputs(tmp_path):
    assert table1.main(["--no-sim", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "table1.csv").exists() and "Table 1" in (tmp_path / "table1.md").read_text()


# --- every experiment script's --quick mode (CI) -------------------------------------------
import importlib  # noqa: E402
import re  # noqa: E402

import pytest  # noqa: E402

#: script -> the files its --quick run must write (relative to --out)
QUICK_OUTPUTS = {
    "table1": ["table1.csv", "table1.md"],
    "stiffness_vs_gamma": ["stiffness_vs_gamma.csv", "stiffness_vs_gamma.md"],
    "stiffness_vs_mu": ["stiffness_vs_mu.csv", "stiffness_vs_mu.md"],
    "identify_paper": ["identify.md", "static_fits.json", "trajectory_lm.json"],
    "regulation": ["regulation.csv", "regulation.md"],
    "scenarios": ["scenarios.csv", "scenarios.md"],
}
_NUMBER = re.compile(r"[-+]?\d+\.\d+(?:[eE][-+]?\d+)?")


@pytest.mark.parametrize("script", list(QUICK_OUTPUTS))
def test_experiment_quick_mode_writes_numbers(script, tmp_path):
    mod = importlib.import_module(f"experiments.{script}")
    assert mod.main(["--quick", "--out", str(tmp_path)]) == 0
    for name in QUICK_OUTPUTS[script]:
        path = tmp_path / name
        assert path.exists(), f"{script} --quick did not write {name}"
        text = path.read_text()
        numbers = [float(x) for x in _NUMBER.findall(text)]
        assert numbers, f"{name} holds no decimal numbers"  # finiteness: the per-script checks below

    if script == "scenarios":  # the union table leaves n/a columns as nan; each row's own results are finite
        import csv

        rows = list(csv.DictReader((tmp_path / "scenarios.csv").open()))
        own = {"pulse": ("deflection_deg", "deflection_static_deg"),
               "foam": ("penetration_mm", "penetration_static_mm", "contact_force_N")}
        assert {r["scenario"] for r in rows} == set(own) and all(r["ok"] == "True" for r in rows)
        assert all(np.isfinite(float(r[k])) for r in rows for k in own[r["scenario"]])

    if script == "regulation":  # one row per bundled run (+ the 15-deg run as gamma = 1), all finite
        import csv

        rows = list(csv.DictReader((tmp_path / "regulation.csv").open()))
        assert len(rows) == len(table1.RUNS) + 1 and all(r["ok"] == "True" for r in rows)
        assert all(np.isfinite(float(r[k])) for r in rows for k in ("rmse_theta_deg", "rmse_dL_mm"))


def test_rig_dynamics_probes_arguments():
    # bad --shifts / --parts stop before any work (argparse's exit 2); probe D's time alignment is
    # the library's RigPlant.command_lead (tests/test_rig.py)
    from experiments import rig_dynamics_probes as rdp

    for argv in (["--shifts", "1,2"], ["--shifts", "0,-1"], ["--shifts", "a"], ["--parts", "AX"], ["--parts", "C"],
                 ["--leads", "1.1"], ["--leads", "-0.25"], ["--leads", "x"], ["--leads", "nan"]):
        with pytest.raises(SystemExit) as e:
            rdp.main(argv)
        assert e.value.code == 2
