"""Run-file loader, calibration fit and cable-label mapping (issue 4)."""

import numpy as np
import pytest
from conftest import DATA

import tendon_jax as tj
from tendon_jax.io import (
    CableCalibration,
    check_cable_mapping,
    fit_calibration,
    paper_difference_tensions,
    read_run,
    write_run,
)

RUNS = sorted((DATA / "closed_loop").glob("regulation_*.csv"))
GOOD = "time_s,theta_deg,L1_mm,L2_mm\n" + "".join(
    f"{0.05 * i},{5 * (1 - np.exp(-i / 5)):.6f},{252 + 9 * (1 - np.exp(-i / 5)):.4f},{252 - 13 * (1 - np.exp(-i / 5)):.4f}\n"
    for i in range(40)
)


def _write(tmp_path, text, name="run.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_paper_runs_in_si():
    assert len(RUNS) == 9
    run = read_run(RUNS[0])
    assert run.t[0] == 0 and np.all(np.diff(run.t) > 0)
    raw = np.genfromtxt(RUNS[0], delimiter=",", names=True)
    np.testing.assert_allclose(run.theta, np.radians(raw["theta_deg"]))
    np.testing.assert_allclose(run.lengths[:, 1], 1e-3 * raw["L2_mm"])
    mean, sd, k = run.steady_state()
    assert k > 50 and sd < np.radians(0.2)


def test_extra_columns_comments_and_roundtrip(tmp_path):
    lines = GOOD.splitlines()
    text = "# logged by the hardware loop\n" + lines[0] + ",u1_N,saturated\n" + "".join(l + ",1.0,0\n" for l in lines[1:])
    run = read_run(_write(tmp_path, text))
    assert run.t.shape == (40,)
    write_run(tmp_path / "back.csv", run)
    back = read_run(tmp_path / "back.csv")
    np.testing.assert_allclose(back.theta, run.theta, rtol=1e-12)
    np.testing.assert_allclose(back.lengths, run.lengths, rtol=1e-12)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s: s.replace("L2_mm", "L3_mm"), "missing column(s) L2_mm"),
        (lambda s: s.replace("\n0.1,", "\n0.01,", 1), "strictly increasing"),
        (lambda s: s.replace("\n0.1,", "\n0.1,nan,", 1).replace("nan,0.", "nan,", 1), "non-finite"),
        (lambda s: s.replace("\n0.1,", "\n0.1,abc,", 1).replace("abc,0.", "abc,", 1), "not a number"),
        (lambda s: "\n".join(s.splitlines()[:5]) + "\n", "need at least 10"),
    ],
)
def test_loader_errors(tmp_path, mutate, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_run(_write(tmp_path, mutate(GOOD)))


def test_detects_radians_and_metres(tmp_path):
    rows = GOOD.splitlines()
    rad = [rows[0]] + [
        ",".join([a, repr(float(np.radians(float(b)))), c, d]) for a, b, c, d in (r.split(",") for r in rows[1:])
    ]
    with pytest.raises(ValueError, match="radians"):
        read_run(_write(tmp_path, "\n".join(rad) + "\n"))
    assert read_run(_write(tmp_path, "\n".join(rad) + "\n"), check_units=False).t.shape == (40,)
    metres = [rows[0]] + [
        ",".join([a, b, repr(float(c) / 1e3), repr(float(d) / 1e3)]) for a, b, c, d in (r.split(",") for r in rows[1:])
    ]
    with pytest.raises(ValueError, match="metres"):
        read_run(_write(tmp_path, "\n".join(metres) + "\n"))
    with pytest.raises(ValueError, match="no such run file"):
        read_run(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="theta_rad"):
        read_run(_write(tmp_path, GOOD.replace("theta_deg", "theta_rad")))


@pytest.fixture(scope="module")
def calibration():
    return fit_calibration(DATA)


def test_calibration_explains_the_two_published_fits(calibration):
    cal, rep = calibration
    # the refit reproduces both published lines
    assert rep["refit"]["u2_vs_L2"]["slope_N_per_mm"] == pytest.approx(-0.4364, rel=2e-3)
    assert rep["refit"]["tau1_vs_dL"]["slope_N_per_mm"] == pytest.approx(-0.2238, rel=2e-3)
    # the two files are the same samples: tau1 deviations mirror -u2 deviations
    assert rep["pairing"]["within_config_corr_tau1_u2"] < -0.95
    assert rep["pairing"]["within_config_slope_tau1_on_u2"] == pytest.approx(-1.0, abs=0.1)
    # the lengthened cable keeps a small, nearly constant tension (no Hooke unloading)
    lc = rep["lengthened_cable"]
    assert 1.0 < lc["u1_N_min"] < lc["u1_N_max"] < 3.0
    assert abs(lc["slope_N_per_mm"]) < 0.05 * abs(rep["refit"]["u2_vs_L2"]["slope_N_per_mm"])
    # so the difference slope is the per-cable slope times the shortened share of dL
    ex = rep["explanation"]
    assert 0.4 < ex["shortened_share_of_dL"] < 0.6
    assert ex["predicted_difference_slope_N_per_mm"] == pytest.approx(ex["observed_difference_slope_N_per_mm"], rel=0.03)


def test_calibration_reproduces_its_samples(calibration):
    cal, _ = calibration
    a = np.genfromtxt(DATA / "calibration_u2_vs_L2.csv", delimiter=",", names=True)
    b = np.genfromtxt(DATA / "calibration_tau1_vs_dL.csv", delimiter=",", names=True)
    l2, l1 = 1e-3 * a["L2_mm"], 1e-3 * (a["L2_mm"] + b["dL_mm"])
    u = np.asarray(cal.tensions(np.stack([l1, l2], 1)))  # model labels: (u(L2), u(L1))
    assert np.sqrt(np.mean((u[:, 0] - a["u2_N"]) ** 2)) < 0.35
    assert np.sqrt(np.mean(((u[:, 1] - u[:, 0]) - b["tau1_N"]) ** 2)) < 0.4
    d = cal.to_dict()
    assert CableCalibration.from_dict(d).to_dict() == d


def test_cable_mapping_from_data(calibration):
    """Data cable 2 (shortened for theta > 0) is model cable 1, which bends towards +theta."""
    cal, _ = calibration
    runs = [read_run(p) for p in RUNS]
    ss = tj.steady_states(runs, cal)
    assert np.all(ss.theta > 0) and np.all(ss.lengths[:, 1] < ss.lengths[:, 0])
    check_cable_mapping(ss.theta, ss.lengths)
    with pytest.raises(ValueError, match="contradicts"):
        check_cable_mapping(ss.theta, ss.lengths, model_of_data=(0, 1))
    # model-labelled tensions: cable 1 pulls harder, and in the model that bends to +theta
    assert np.all(ss.u[:, 0] > ss.u[:, 1])
    robot = tj.Robot.paper()
    force = tj.input_matrix(robot, np.zeros(6)) @ np.array([1.0, 0.0])
    assert np.all(np.asarray(force) > 0)
    theta = tj.predict_static_theta([8.6114, 0.001, 1.2143, -2.9015], ss.u, 6)
    assert np.all(theta > 0)
    # the paper's difference fit also gives the pulling cable as model cable 1
    ud = np.asarray(paper_difference_tensions(ss.lengths))
    assert np.all(ud[:, 0] > 0) and np.all(ud[:, 1] == 0)


def test_calibration_errors(tmp_path):
    with pytest.raises(ValueError, match="no such calibration file"):
        fit_calibration(tmp_path)
    (tmp_path / "calibration_u2_vs_L2.csv").write_text("L2_mm,u2_N\n" + "".join(f"{250 - i},{2 + 0.4 * i}\n" for i in range(6)))
    (tmp_path / "calibration_tau1_vs_dL.csv").write_text("dL_mm,tau1_N\n" + "".join(f"{4 * i},{-0.2 * i}\n" for i in range(5)))
    with pytest.raises(ValueError, match="row by row"):
        fit_calibration(tmp_path)
    with pytest.raises(ValueError, match="model_of_data"):
        CableCalibration(1.0, 1.0, model_of_data=(1, 1))
