"""The exported controller: jax.export artefact, numpy law, library law agree; metadata; errors."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tendon_jax as tj
from tendon_jax._export import (
    PARAM_NAMES,
    controller_params,
    export_controller,
    jitted_law,
    load_controller,
    numpy_control_law,
)

pytest.importorskip("flatbuffers")  # jax.export serialisation needs it

ROBOT = tj.Robot.paper()


@pytest.fixture(scope="module")
def artefact(tmp_path_factory):
    ctrl = tj.Controller.for_robot(ROBOT, theta_ref=math.radians(10.0), gamma=1.0, K_d=1.0, tau2=0.3, u_max=6.0)
    path = tmp_path_factory.mktemp("ctrl") / "controller.json"
    export_controller(ctrl, path, extra_meta={"note": "test"})
    return ctrl, path, load_controller(path)


def _controllers():
    # positive/negative targets, stiffening, finite/infinite u_max, no damping
    return [
        tj.Controller.for_robot(ROBOT, theta_ref=math.radians(10.0), gamma=1.0, K_d=1.0, tau2=0.3, u_max=6.0),
        tj.Controller.for_robot(ROBOT, theta_ref=math.radians(-8.0), gamma=0.1, K_d=0.0, tau2=2.0),
        tj.Controller.for_robot(ROBOT, theta_ref=math.radians(15.0), gamma=5.0, K_d=10.0, tau2=0.0, u_max=3.0),
    ]


def _states(n, k=40, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, 0.08, (k, n))  # links not all equal: the law must still agree
    q_dot = rng.normal(0.0, 0.5, (k, n))
    return q, q_dot


def test_exported_numpy_and_library_agree(artefact):
    _, _, loaded = artefact
    q, q_dot = _states(ROBOT.n)
    n_sat = 0
    for ctrl in _controllers():
        params = controller_params(ctrl)
        for qi, qdi in zip(q, q_dot):
            lib = tj.control_law(ctrl, jnp.asarray(qi), jnp.asarray(qdi))
            exp = loaded(qi, qdi, params=params)
            npy = numpy_control_law(params, qi, qdi)
            for name in ("u", "u_raw", "tau"):
                ref = np.asarray(getattr(lib, name))
                np.testing.assert_allclose(getattr(exp, name), ref, rtol=0, atol=1e-12)
                np.testing.assert_allclose(getattr(npy, name), ref, rtol=0, atol=1e-12)
            assert exp.saturated == npy.saturated == bool(lib.saturated)
            n_sat += int(npy.saturated)
    # the sample exercised the clipping (negative u_raw and u_max) on both backends
    assert 0 < n_sat < 3 * len(q)


def test_tensions_never_negative_nor_above_u_max(artefact):
    _, _, loaded = artefact
    q, q_dot = _states(ROBOT.n, k=200, seed=1)
    unbounded = loaded.with_params(u_max=math.inf)
    seen_above = False
    for qi, qdi in zip(3 * q, 3 * q_dot):
        for out in (loaded(qi, qdi), numpy_control_law(loaded.params, qi, qdi)):
            assert np.all(out.u >= 0.0) and np.all(out.u <= 6.0)  # u_max = 6 N in the artefact
            assert out.saturated == bool(np.any(out.u != out.u_raw))
        free = unbounded(qi, qdi)
        assert np.all(free.u >= 0.0)
        seen_above |= bool(np.any(free.u > 6.0))
    assert seen_above  # the sample reaches beyond u_max, so the upper clip was exercised


def test_sign_convention_cable1_bends_towards_positive_theta(artefact):
    _, _, loaded = artefact
    n = ROBOT.n
    # Holding a positive bend at rest needs cable 1 to pull harder, a negative one cable 2.
    pos = loaded.with_params(u_max=math.inf)(np.full(n, math.radians(10.0)), np.zeros(n))
    tau2 = 1.5 * float(tj.min_feasible_tau2(tj.Controller.for_robot(ROBOT, theta_ref=math.radians(-8.0)))) + 0.1
    neg = loaded.with_params(theta_ref=math.radians(-8.0), tau2=tau2, u_max=math.inf)(np.full(n, math.radians(-8.0)), np.zeros(n))
    assert not neg.saturated
    assert pos.u[0] > pos.u[1] > 0 and neg.u[1] > neg.u[0] > 0
    # and the lumped model's generalised force G(q) u of those tensions balances grad U:
    lumped = tj.Robot.paper(input_model="lumped")
    for th, out in ((10.0, pos), (-8.0, neg)):
        q = jnp.full(n, math.radians(th))
        np.testing.assert_allclose(tj.input_matrix(lumped, q) @ out.u, tj.potential_gradient(lumped, q), atol=1e-12)


def test_metadata_describes_the_artefact(artefact):
    ctrl, path, loaded = artefact
    doc = json.loads(path.read_text())
    assert doc["format"] == "tendon_jax.controller/1"
    assert doc["n"] == ROBOT.n and doc["dtype"] == "float64"
    assert doc["param_names"] == list(PARAM_NAMES)
    assert doc["library_version"] == tj.__version__ and doc["jax_version"] == jax.__version__
    assert doc["units"]["theta_ref"] == "rad"
    assert [i["name"] for i in doc["inputs"]] == ["params", "q", "q_dot"]
    assert [o["name"] for o in doc["outputs"]] == ["u", "u_raw", "tau", "saturated"]
    for k in PARAM_NAMES:
        assert doc["params"][k] == pytest.approx(float(getattr(ctrl, k)), rel=0, abs=0)
    assert doc["meta"] == {"note": "test"}
    np.testing.assert_array_equal(loaded.params, controller_params(ctrl))


def test_infinite_u_max_round_trips_as_null(tmp_path):
    ctrl = tj.Controller.for_robot(ROBOT, theta_ref=0.1)
    path = tmp_path / "c.json"
    export_controller(ctrl, path)
    assert json.loads(path.read_text())["params"]["u_max"] is None
    npc = load_controller(path, backend="numpy")
    assert npc.backend == "numpy" and math.isinf(npc.params[-1])


def test_changing_gains_never_recompiles(artefact):
    _, _, loaded = artefact
    n = ROBOT.n
    loaded.warmup()
    before = loaded.fn._cache_size()
    for th in (0.0, 0.1, -0.2):
        c2 = loaded.with_params(theta_ref=th, gamma=2.0)
        assert c2.fn is loaded.fn
        out = c2(np.full(n, 0.05), np.zeros(n))
        ref = numpy_control_law(c2.params, np.full(n, 0.05), np.zeros(n))
        np.testing.assert_allclose(out.u_raw, ref.u_raw, rtol=0, atol=1e-12)
    assert loaded.fn._cache_size() == before == 1


def test_jitted_baseline_agrees(artefact):
    ctrl, _, loaded = artefact
    base = jitted_law(ctrl)
    q, q_dot = _states(ROBOT.n, k=5, seed=3)
    for qi, qdi in zip(q, q_dot):
        np.testing.assert_allclose(base(qi, qdi).u, loaded(qi, qdi).u, rtol=0, atol=1e-12)


def test_singular_input_matrix_gives_nan_not_a_number(artefact):
    # g0 + g1_coef sin(theta) = 0 at theta = asin(-g0 / g1_coef): the library raises, the
    # exported and numpy laws return NaN (the loop's NaN check safe-stops on it).
    _, _, loaded = artefact
    theta = math.asin(-float(ROBOT.g0) / float(ROBOT.g1_coef))
    q = np.full(ROBOT.n, theta)
    p = loaded.params.copy()
    p[PARAM_NAMES.index("g0")] = -float(ROBOT.g1_coef) * math.sin(theta)  # exactly zero in float64
    assert np.all(np.isnan(loaded(q, np.zeros(ROBOT.n), params=p).u_raw[:1]))
    assert np.isnan(numpy_control_law(p, q, np.zeros(ROBOT.n)).u_raw[0])


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d.update(format="nope"), "format"),
        (lambda d: d.pop("exported"), "exported"),
        (lambda d: d["params"].update(gamma=-1.0), "gamma"),
        (lambda d: d["params"].pop("K_d"), "K_d"),
        (lambda d: d.update(exported="AAAA"), "deserialise"),
        (lambda d: d.update(n=0), "n must be"),
    ],
)
def test_bad_artefacts_raise_naming_the_field(artefact, tmp_path, edit, match):
    _, path, _ = artefact
    doc = json.loads(path.read_text())
    edit(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match):
        load_controller(bad)


def test_missing_file_and_bad_backend(tmp_path, artefact):
    with pytest.raises(ValueError, match="no such controller file"):
        load_controller(tmp_path / "none.json")
    with pytest.raises(ValueError, match="backend"):
        load_controller(artefact[1], backend="torch")
