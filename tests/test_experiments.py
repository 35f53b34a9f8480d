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
