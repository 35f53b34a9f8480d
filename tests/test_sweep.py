"""Batched sweeps (tendon_jax._sweep): metrics against host recomputation, mismatch naming,
chunk padding, CSV/npz/plot, the CLI, and sharded / multi-process runs equal to one device."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax import _fast as F
from tendon_jax import _sweep as S

from conftest import REPO

DEG = np.pi / 180
DUR = 1.0


@pytest.fixture(scope="module")
def robot():
    return tj.Robot.paper()


@pytest.fixture(scope="module")
def base(robot):
    return tj.Controller.for_robot(robot, theta_ref=5 * DEG)


def test_parse_range():
    np.testing.assert_allclose(S.parse_range("0:1:3"), [0, 0.5, 1])
    np.testing.assert_allclose(S.parse_range("0.01:10:4", log=True), [0.01, 0.1, 1, 10])
    np.testing.assert_allclose(S.parse_range("1:100:3:log"), [1, 10, 100])
    np.testing.assert_allclose(S.parse_range("1,2.5"), [1, 2.5])
    np.testing.assert_allclose(S.parse_range("5"), [5])
    for bad in ("a:b:c", "1:2", "0:1:0", "0:1:3:sqrt", "nan"):
        with pytest.raises(ValueError):
            S.parse_range(bad)
    with pytest.raises(ValueError, match="log"):
        S.parse_range("0:1:3", log=True)


@pytest.fixture(scope="module")
def small(robot, base):
    # 4 runs in chunks of 3: the second chunk is padded, K_T on.
    axes = {"gamma": [0.5, 3.0], "K_d": [0.2, 1.0]}
    return axes, S.sweep(robot, base, axes, duration=DUR, chunk=3, stiffness=True, progress=False)


def _host_metrics(traj, theta_ref, band=0.02):
    th = np.asarray(traj.theta)
    ts = np.asarray(traj.ts)
    e = (th - theta_ref) / theta_ref
    outside = np.nonzero(np.abs(e) > band)[0]
    return {
        "overshoot_pct": 100 * max(e.max(), 0.0),
        "steady_state_error_deg": np.degrees(abs(th[-1] - theta_ref)),
        "u_peak_N": float(np.max(traj.u)),
        "settle_bracket": (ts[outside[-1]], ts[min(outside[-1] + 1, len(ts) - 1)]) if len(outside) else (0, 0),
        "t90": ts[np.argmax(th >= 0.9 * theta_ref)] if np.any(th >= 0.9 * theta_ref) else np.inf,
    }


def test_metrics_match_host_recomputation(robot, base, small):
    axes, res = small
    assert res.n_runs == 4 and res.columns()[:2] == ["gamma", "K_d"]
    for i, run in enumerate(S.grid_product(axes)):
        g, kd = run["gamma"], run["K_d"]
        ctrl = tj.Controller.for_robot(robot, theta_ref=5 * DEG, gamma=g, K_d=kd)
        traj = F.fast_closed_loop(robot, ctrl, DUR)
        want = _host_metrics(traj, 5 * DEG)
        assert res.params["gamma"][i] == g and res.params["K_d"][i] == kd
        for k in ("overshoot_pct", "steady_state_error_deg", "u_peak_N"):
            np.testing.assert_allclose(res.metrics[k][i], want[k], rtol=1e-9, atol=1e-12)
        st = res.metrics["settling_time_s"][i]
        lo, hi = want["settle_bracket"]
        if np.isfinite(st):
            assert lo <= st <= hi
        kt = tj.closed_loop_tip_stiffness(robot, ctrl).K_T * 1e-3
        np.testing.assert_allclose(res.metrics["K_T_N_per_mm"][i], kt, rtol=1e-8)
    # a stiffer gamma settles faster at the same K_d (a real property of the closed loop)
    grid = res.grid("settling_time_s")
    assert grid[1, 0] < grid[0, 0]


def test_outputs_csv_npz_plot(tmp_path, small):
    _, res = small
    res.to_csv(tmp_path / "s.csv")
    lines = (tmp_path / "s.csv").read_text().splitlines()
    assert lines[0].split(",")[:3] == ["gamma", "K_d", "rise_time_s"] and len(lines) == 5
    res.to_npz(tmp_path / "s.npz")
    z = np.load(tmp_path / "s.npz")
    np.testing.assert_allclose(z["mae_deg"], res.metrics["mae_deg"])
    np.testing.assert_allclose(z["axis_gamma"], [0.5, 3.0])
    S.plot_heatmap(res, "settling_time_s", tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_mismatch_names_and_list_mode(robot, base, small):
    _, res = small
    # plant.alpha1 at the model's value is the matched run; a list (runs=) reuses the compiled chunk size 3
    runs = {"gamma": [0.5, 0.5, 0.5], "K_d": [0.2, 0.2, 0.2],
            "plant.alpha1": [float(robot.alpha1), 1.1 * float(robot.alpha1), 1.1 * float(robot.alpha1)],
            "ctrl.alpha1": [float(robot.alpha1), float(robot.alpha1), 1.1 * float(robot.alpha1)]}
    lst = S.sweep(robot, base, runs=runs, duration=DUR, chunk=3, stiffness=True, progress=False)
    np.testing.assert_allclose(lst.metrics["steady_state_error_deg"][0], res.metrics["steady_state_error_deg"][0], rtol=1e-12)
    assert np.all(np.isnan(lst.metrics["theta_rms_deg"]))  # a 1 s run never reaches the 4-8 s window
    th = lst.metrics["steady_state_error_deg"]
    assert th[1] != th[0] and th[2] != th[1]  # plant-only and both-changed runs differ
    # a plain name changes the plant and the controller's model together
    both = S.sweep(robot, base, runs={"gamma": [0.5] * 3, "K_d": [0.2] * 3,
                                      "alpha1": [1.1 * float(robot.alpha1)] * 3},
                   duration=DUR, chunk=3, stiffness=True, progress=False)
    for m, v in both.metrics.items():  # equal up to rounding (two compilations of the same runs)
        np.testing.assert_allclose(v, lst.metrics[m][2], rtol=1e-12, atol=1e-15, err_msg=m)


def test_bad_sweeps(robot, base):
    with pytest.raises(ValueError, match="unknown sweep parameter"):
        S.sweep(robot, base, {"gama": [1.0]}, duration=DUR)
    with pytest.raises(ValueError, match="gamma: must be > 0"):
        S.sweep(robot, base, {"gamma": [0.0, 1.0]}, duration=DUR)
    with pytest.raises(ValueError, match="same length"):
        S.sweep(robot, base, runs={"gamma": [1.0], "K_d": [1.0, 2.0]}, duration=DUR)
    with pytest.raises(ValueError, match="noise_std"):
        S.sweep(robot, base, {"gamma": [1.0]}, duration=DUR, noise_std=0.01)


def test_cli_sweep(tmp_path, small):
    from tendon_jax import cli

    out = tmp_path / "sw.csv"
    # the same chunk, duration and K_T flag as ``small``: the compiled batch is reused
    rc = cli.main(["sweep", "--gamma", "0.5:3:2", "--kd", "0.2,1", "--theta-ref", "5", "--duration", str(DUR),
                   "--chunk", "3", "--stiffness", "--out", str(out), "--plot", str(tmp_path / "sw.png"), "--no-progress"])
    assert rc == 0 and len(out.read_text().splitlines()) == 5
    assert cli.main(["sweep", "--gamma", "0:1:2", "--out", str(out), "--no-progress"]) == 2  # gamma = 0
    assert cli.main(["sweep", "--noise", "0.1", "--out", str(out)]) == 2  # noise without --rate


_CHILD = textwrap.dedent(
    """
    import os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    if len(sys.argv) > 2:
        jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=2, process_id=int(sys.argv[3]))
    import numpy as np
    import tendon_jax as tj
    from tendon_jax import _sweep as S
    robot = tj.Robot.paper()
    ctrl = tj.Controller.for_robot(robot, theta_ref=5 * np.pi / 180)
    axes = {"gamma": [0.5, 1.0, 3.0], "K_d": [0.2, 1.0]}
    kw = dict(duration=0.1, chunk=2, progress=False)
    res = S.sweep(robot, ctrl, axes, **kw)
    out = {"multi": res.metrics}
    if len(sys.argv) == 2 and len(jax.local_devices()) > 1:
        out["single"] = S.sweep(robot, ctrl, axes, devices=jax.local_devices()[:1], **kw).metrics
    if jax.process_index() == 0:
        np.savez(sys.argv[1], **{f"{k}/{m}": v for k, d in out.items() for m, v in d.items()})
    """
)


def _env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    env.update(extra)
    return env


def _load(path):
    z = np.load(path)
    out = {}
    for k in z.files:
        a, m = k.split("/")
        out.setdefault(a, {})[m] = z[k]
    return out


@pytest.fixture(scope="module")
def child_script(tmp_path_factory):
    p = tmp_path_factory.mktemp("child") / "child.py"
    p.write_text(_CHILD)
    return p


def _same(a, b, name):
    # The same runs, the same operations: equal up to the last bit or two (the vectorised
    # loops of a batch of 1 and of 2 can round differently); inf/NaN at the same places.
    np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=name)
    np.testing.assert_allclose(a, b, rtol=1e-13, atol=0, err_msg=name)


@pytest.fixture(scope="module")
def parallel_runs(child_script, tmp_path_factory):
    """Three children at once: one with 2 forced host devices (sharded and 1-device sweeps),
    and two processes of a jax.distributed sweep over loopback."""
    d = tmp_path_factory.mktemp("par")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [subprocess.Popen([sys.executable, str(child_script), str(d / "dev2.npz")],
                              env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))]
    procs += [subprocess.Popen([sys.executable, str(child_script), str(d / "proc2.npz"), f"127.0.0.1:{port}", str(i)],
                               env=_env()) for i in range(2)]
    try:
        codes = [p.wait(timeout=180) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert codes == [0, 0, 0]
    return _load(d / "dev2.npz"), _load(d / "proc2.npz")


def test_sharded_over_two_devices_equals_one_device(parallel_runs):
    dev2, _ = parallel_runs
    for m, v in dev2["single"].items():
        _same(dev2["multi"][m], v, m)
    assert np.all(dev2["multi"]["ok"] == 1)


def test_two_processes_equal_one_process(parallel_runs):
    dev2, proc2 = parallel_runs
    for m, v in dev2["single"].items():
        _same(proc2["multi"][m], v, m)
