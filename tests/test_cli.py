"""The ``tendon-jax simulate`` command: the done-criterion run and every documented bad input."""

import csv
import json

import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax.cli import main, simulate_columns
from tendon_jax.io import save_params


def read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def test_simulate_reaches_target(tmp_path, capsys):
    out = tmp_path / "r.csv"
    rc = main(["simulate", "--theta-ref", "5", "--gamma", "1", "--kd", "1", "--duration", "10", "--out", str(out)])
    assert rc == 0
    header, data = read_csv(out)
    assert header == simulate_columns(6)
    theta = data[:, header.index("theta_deg")]
    assert abs(theta[-1] - 5.0) < 0.01
    assert data[:, header.index("u1_N")].min() >= 0 and data[:, header.index("u2_N")].min() >= 0
    # theta is q_sum / n, and the tip is consistent with the joint angles
    q = data[:, [header.index(f"q{i}_rad") for i in range(1, 7)]]
    np.testing.assert_allclose(np.degrees(q.mean(1)), theta, rtol=1e-9)
    np.testing.assert_allclose(data[:, header.index("tip_angle_deg")], np.degrees(q.sum(1)), rtol=1e-9)
    assert data[-1, header.index("tip_y_mm")] > 0
    assert "theta(end)" in capsys.readouterr().out


def test_columns_params_and_tip_force(tmp_path):
    params = tmp_path / "p.json"
    save_params(params, tj.Robot.paper(4), meta={"note": "test"})
    out = tmp_path / "r.csv"
    rc = main(["simulate", "--theta-ref", "3", "--duration", "1", "--rate", "0", "--params", str(params),
               "--tip-force", "0", "-0.05", "--columns", "time_s,theta_deg,q4_rad", "--out", str(out)])
    assert rc == 0
    header, data = read_csv(out)
    assert header == ["time_s", "theta_deg", "q4_rad"]
    assert data.shape[0] == 101


@pytest.mark.parametrize("argv, match", [
    (["--theta-ref", "5", "--gamma", "-1"], "--gamma: must be > 0"),
    (["--theta-ref", "5", "--kd", "-0.5"], "--kd: must be >= 0"),
    (["--theta-ref", "nan"], "--theta-ref: expected a finite number"),
    (["--theta-ref", "5", "--tau2", "inf"], "--tau2: expected a finite number"),
    (["--theta-ref", "5", "--duration", "0"], "--duration: must be > 0"),
    (["--theta-ref", "5", "--columns", "time_s,bogus"], "unknown column"),
    (["--theta-ref", "5", "--rate", "0", "--noise", "0.1"], "need a sampled-data loop"),
    (["--gamma", "1"], "required: --theta-ref"),
])
def test_bad_arguments_one_line(tmp_path, capsys, argv, match):
    rc = main(["simulate", *argv, "--out", str(tmp_path / "x.csv")])
    err = capsys.readouterr().err
    assert rc == 2
    assert match in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_bad_params_files(tmp_path, capsys):
    good = json.loads(json.dumps({"format": "tendon_jax.params/1",
                                  "robot": tj.io.robot_to_dict(tj.Robot.paper())}))
    cases = {}
    missing = json.loads(json.dumps(good)); del missing["robot"]["alpha1"]; cases["missing"] = (missing, "missing field(s) alpha1")
    extra = json.loads(json.dumps(good)); extra["robot"]["colour"] = 1; cases["extra"] = (extra, "unknown field(s) colour")
    neg = json.loads(json.dumps(good)); neg["robot"]["masses"][0] = -1.0; cases["neg"] = (neg, "masses: must be > 0")
    top = json.loads(json.dumps(good)); top["gains"] = {}; cases["top"] = (top, "unknown top-level field(s) gains")
    for name, (doc, match) in cases.items():
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(doc))
        rc = main(["simulate", "--theta-ref", "5", "--params", str(p), "--out", str(tmp_path / "x.csv")])
        err = capsys.readouterr().err
        assert rc == 2 and match in err and err.count("\n") == 1, (name, err)
    (tmp_path / "broken.json").write_text("{not json")
    assert main(["simulate", "--theta-ref", "5", "--params", str(tmp_path / "broken.json"), "--out", "x.csv"]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert main(["simulate", "--theta-ref", "5", "--params", str(tmp_path / "none.json"), "--out", "x.csv"]) == 2
    assert "no such params file" in capsys.readouterr().err


def test_params_roundtrip(tmp_path):
    r = tj.Robot.paper(5, link_mass=0.02, potential="nonlinear", k_spring=3.0, input_model="lumped")
    save_params(tmp_path / "p.json", r, meta={"fitted_on": ["a.csv"]})
    r2, meta = tj.io.load_params(tmp_path / "p.json")
    assert meta == {"fitted_on": ["a.csv"]}
    assert r2.potential == "nonlinear" and r2.input_model == "lumped" and r2.n == 5
    np.testing.assert_allclose(np.asarray(r2.masses), np.asarray(r.masses))
