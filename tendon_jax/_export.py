"""The exported controller: one JSON artefact with a ``jax.export`` serialisation inside.

:func:`export_controller` writes the PBC law of :func:`tendon_jax.control_law` as a
``jax.export`` serialisation (StableHLO) together with JSON metadata (units, ``n``,
gains, model parameters, library and jax versions, the input/output layout).
:func:`load_controller` reads it back as a callable that needs no model code: the
loop on the robot runs this artefact. The gains and model parameters are a flat array
*input* of the exported function (layout :data:`PARAM_NAMES`), baked in as defaults
by the loader, so changing a gain never needs a re-export nor a recompile.

:func:`numpy_control_law` is the same law written again from the paper's equations in
plain numpy, for machines without jaxlib (``load_controller(path, backend="numpy")``
reads the same artefact without importing jax). It agrees with the exported law to
1e-12 in float64 (``tests/test_export.py``).

Artefact format (``"format": "tendon_jax.controller/1"``)::

    {
      "format": "tendon_jax.controller/1",
      "library_version": "0.1.0", "jax_version": "0.10.0", "created_utc": "...",
      "n": 6, "dtype": "float64", "platforms": ["cpu"],
      "params": {"theta_ref": 0.17, "gamma": 1.0, ..., "u_max": null},   # SI; null = inf
      "param_names": ["theta_ref", ..., "u_max"],
      "units": {...},
      "inputs": [...], "outputs": [...],                                 # layout
      "law": "...",
      "exported": "<base64 of jax.export.Exported.serialize()>"
    }
"""

from __future__ import annotations

import base64
import datetime as _dt
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

CONTROLLER_FORMAT = "tendon_jax.controller/1"

#: Layout of the flat parameter vector, an input of the exported function (SI units).
PARAM_NAMES = ("theta_ref", "gamma", "K_d", "tau2", "alpha1", "alpha2", "g0", "g1_coef", "u_max")

PARAM_UNITS = {
    "theta_ref": "rad",
    "gamma": "N m/rad",
    "K_d": "N m s/rad",
    "tau2": "N",
    "alpha1": "N m",
    "alpha2": "N m/rad",
    "g0": "m",
    "g1_coef": "m",
    "u_max": "N (null = no upper limit)",
}

_LAW_NOTE = (
    "tendon_jax.control_law: u = (tau1 + tau2, tau2) clipped to [0, u_max], "
    "tau1 = [mean(grad U - grad U_d) - K_d sum(q_dot) - 2 g1 tau2] / (g0 + g1), "
    "g1 = g1_coef sin(mean q) (eqs. (u:control)-(tau:3)); erratum: tau_es uses "
    "(grad U - grad U_d). Where g0 + g1 = 0 the exported law returns NaN (the library "
    "raises): jax.export cannot serialise the host callback of eqx.error_if."
)


class ControllerStep(NamedTuple):
    """One evaluation of the law, as numpy arrays.

    - ``u``: ``(2,)`` applied tensions [N], clipped to [0, u_max];
    - ``u_raw``: ``(2,)`` tensions before clipping [N];
    - ``tau``: ``(2,)`` (tau1, tau2) [N];
    - ``saturated``: whether clipping changed ``u_raw``.
    """

    u: np.ndarray
    u_raw: np.ndarray
    tau: np.ndarray
    saturated: bool


# ---------------------------------------------------------------------------------
# parameters <-> flat vector
# ---------------------------------------------------------------------------------


def controller_params(ctrl) -> np.ndarray:
    """The controller's gains and model as the flat ``(9,)`` vector of :data:`PARAM_NAMES`."""
    return np.array([float(np.asarray(getattr(ctrl, k))) for k in PARAM_NAMES], dtype=float)


def _params_to_json(params) -> dict[str, Any]:
    out = {}
    for k, v in zip(PARAM_NAMES, np.asarray(params, dtype=float)):
        out[k] = None if (k == "u_max" and math.isinf(v)) else float(v)
    return out


def _params_from_json(d: dict[str, Any], where: str) -> np.ndarray:
    if not isinstance(d, dict):
        raise ValueError(f"{where}.params: expected an object, got {type(d).__name__}")
    missing = [k for k in PARAM_NAMES if k not in d]
    extra = [k for k in d if k not in PARAM_NAMES]
    if missing or extra:
        raise ValueError(
            f"{where}.params: missing {missing or 'none'}, unknown {extra or 'none'} (allowed: {', '.join(PARAM_NAMES)})"
        )
    vals = []
    for k in PARAM_NAMES:
        v = d[k]
        if k == "u_max" and v is None:
            v = math.inf
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
            raise ValueError(f"{where}.params.{k}: expected a number, got {v!r}")
        vals.append(float(v))
    return _check_params(np.asarray(vals), where=f"{where}.params")


def _check_params(p: np.ndarray, where: str = "params") -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.shape != (len(PARAM_NAMES),):
        raise ValueError(f"{where}: expected shape ({len(PARAM_NAMES)},) in the order {PARAM_NAMES}, got {p.shape}")
    d = dict(zip(PARAM_NAMES, p))
    if not d["gamma"] > 0:
        raise ValueError(f"{where}.gamma: must be > 0, got {d['gamma']}")
    for k in ("K_d", "tau2"):
        if not d[k] >= 0:
            raise ValueError(f"{where}.{k}: must be >= 0, got {d[k]}")
    if not d["u_max"] > 0:
        raise ValueError(f"{where}.u_max: must be > 0 (inf = none), got {d['u_max']}")
    for k in ("theta_ref", "gamma", "K_d", "tau2", "alpha1", "alpha2", "g0", "g1_coef"):
        if not math.isfinite(d[k]):
            raise ValueError(f"{where}.{k}: must be finite, got {d[k]}")
    return p


# ---------------------------------------------------------------------------------
# the numpy law (written independently from the paper's equations)
# ---------------------------------------------------------------------------------


def numpy_control_law(params, q, q_dot) -> ControllerStep:
    """The PBC law in plain numpy (eqs. (u:control)-(tau:3)), no jax needed.

    ``params``: ``(9,)`` in the order of :data:`PARAM_NAMES` (SI units);
    ``q`` [rad], ``q_dot`` [rad/s]: ``(n,)``. Returns a :class:`ControllerStep`.

    With G_N = 1_n, G_N^+ = 1^T/n, grad U = alpha1 sin(q_sum) 1 + alpha2 q and
    grad U_d = gamma sin(q_sum - n theta_star) 1 + alpha2 (q - theta_star 1):

        G_N^+ (grad U - grad U_d) = alpha1 sin(q_sum) - gamma sin(q_sum - n theta_star) + alpha2 theta_star,

    tau1 = [that - K_d sum(q_dot) - 2 g1 tau2] / (g0 + g1), g1 = g1_coef sin(q_sum/n),
    and u = (tau1 + tau2, tau2) clipped to [0, u_max].

    Erratum: the paper prints tau_es with (grad U_d - grad U); the sign here is the one
    its own stability proof needs (as in :func:`tendon_jax.control_law`).
    Where g0 + g1 = 0 (the input matrix is singular) the tensions are NaN.
    """
    theta_ref, gamma, k_d, tau2, alpha1, alpha2, g0, g1_coef, u_max = (float(x) for x in params)
    q = np.asarray(q, dtype=float)
    q_dot = np.asarray(q_dot, dtype=float)
    n = q.shape[-1]
    q_sum = float(np.sum(q))
    g1 = g1_coef * math.sin(q_sum / n)
    g = g0 + g1
    shaped = alpha1 * math.sin(q_sum) - gamma * math.sin(q_sum - n * theta_ref) + alpha2 * theta_ref
    num = shaped - k_d * float(np.sum(q_dot)) - 2.0 * g1 * tau2
    tau1 = num / g if g != 0.0 else math.nan
    tau = np.array([tau1, tau2])
    u_raw = np.array([tau1 + tau2, tau2])
    u = np.minimum(np.maximum(u_raw, 0.0), u_max)
    # NaN propagates through min/max as NaN in numpy: a NaN law is never "unsaturated".
    saturated = bool(np.any(u != u_raw))
    return ControllerStep(u=u, u_raw=u_raw, tau=tau, saturated=saturated)


class NumpyController:
    """The numpy law with its parameters bound: ``ctrl(q, q_dot) -> ControllerStep``.

    ``params``: ``(9,)`` (:data:`PARAM_NAMES`), ``n``: number of links.
    """

    backend = "numpy"

    def __init__(self, params, n: int, metadata: dict[str, Any] | None = None):
        self.params = _check_params(np.array(params, dtype=float))
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: number of links must be an integer >= 1, got {n!r}")
        self.n = n
        self.metadata = metadata or {}

    def __call__(self, q, q_dot, params=None) -> ControllerStep:
        return numpy_control_law(self.params if params is None else params, q, q_dot)

    def warmup(self) -> None:
        """Nothing to compile."""

    def with_params(self, **changes) -> "NumpyController":
        """A copy with some parameters changed (by name, SI units)."""
        return NumpyController(_replace(self.params, changes), self.n, self.metadata)


def _replace(params, changes):
    p = np.array(params, dtype=float)
    for k, v in changes.items():
        if k not in PARAM_NAMES:
            raise ValueError(f"{k}: not a controller parameter (allowed: {', '.join(PARAM_NAMES)})")
        p[PARAM_NAMES.index(k)] = float(v)
    return _check_params(p)


# ---------------------------------------------------------------------------------
# jax side
# ---------------------------------------------------------------------------------


def _flat_law(params, q, q_dot, *, n: int):
    """The library's law as a function of the flat parameter vector (traced, exportable)."""
    import jax.numpy as jnp

    from ._control import Controller, desired_potential_gradient, model_potential_gradient

    ctrl = Controller(*(params[i] for i in range(len(PARAM_NAMES) - 1)), u_max=params[-1], n=n)
    # Same composition as control_law but without eqx.error_if (its host callback
    # cannot be serialised): a singular input matrix gives NaN, which the loop's NaN
    # check turns into a safe stop.
    g1 = ctrl.g1_coef * jnp.sin(jnp.mean(q))
    g = ctrl.g0 + g1
    g = jnp.where(g == 0, jnp.nan, g)
    tau_es = jnp.mean(model_potential_gradient(ctrl, q) - desired_potential_gradient(ctrl, q)) / g
    tau_da = -ctrl.K_d * jnp.sum(q_dot) / g
    tau_st = -2.0 * g1 * ctrl.tau2 / g
    tau1 = tau_es + tau_da + tau_st
    tau = jnp.stack([tau1, ctrl.tau2 * jnp.ones_like(tau1)])
    u_raw = jnp.stack([tau[0] + tau[1], tau[1]])
    u = jnp.clip(u_raw, 0.0, ctrl.u_max)
    return u, u_raw, tau, jnp.any(u != u_raw)


def jitted_law(ctrl):
    """The plain jitted library law ``(q, q_dot) -> ControllerStep`` for ``ctrl`` (the baseline).

    ``ctrl`` is a :class:`tendon_jax.Controller`; it is closed over, so build a new one to
    change gains.
    """
    import jax

    from ._control import control_law

    @jax.jit
    def f(q, q_dot):
        o = control_law(ctrl, q, q_dot)
        return o.u, o.u_raw, o.tau, o.saturated

    class _Jitted:
        backend = "jit"
        n = ctrl.n
        params = controller_params(ctrl)
        fn = f

        def __call__(self, q, q_dot, params=None):
            u, u_raw, tau, sat = f(q, q_dot)
            return ControllerStep(np.asarray(u), np.asarray(u_raw), np.asarray(tau), bool(sat))

        def warmup(self):
            z = np.zeros(ctrl.n)
            self(z, z)

    return _Jitted()


class LoadedController:
    """An exported controller loaded back: ``ctrl(q, q_dot) -> ControllerStep``.

    Needs no model code: it calls the deserialised ``jax.export.Exported`` (jit-compiled
    once, on :meth:`warmup` or the first call) with the parameters of its metadata.

    - ``n``: number of links; ``params``: ``(9,)`` bound parameters (:data:`PARAM_NAMES`);
    - ``metadata``: the artefact's JSON metadata (without the serialisation);
    - ``exported``: the ``jax.export.Exported``; ``fn``: its jitted ``call``.
    """

    backend = "jax"

    def __init__(self, exported, params, metadata: dict[str, Any], fn=None):
        import jax

        self.exported = exported
        self.metadata = metadata
        self.n = int(metadata["n"])
        self.dtype = np.dtype(metadata["dtype"])
        self.params = _check_params(np.array(params, dtype=float))
        self.fn = fn if fn is not None else jax.jit(exported.call)

    def __call__(self, q, q_dot, params=None) -> ControllerStep:
        p = self.params if params is None else params
        dt = self.dtype
        u, u_raw, tau, sat = self.fn(
            np.asarray(p, dt), np.asarray(q, dt).reshape(self.n), np.asarray(q_dot, dt).reshape(self.n)
        )
        return ControllerStep(np.asarray(u), np.asarray(u_raw), np.asarray(tau), bool(sat))

    def warmup(self) -> None:
        """Compile now (once), so that the control loop never compiles."""
        z = np.zeros(self.n)
        self(z, z)

    def with_params(self, **changes) -> "LoadedController":
        """A copy with some parameters changed (by name, SI units); shares the compiled function."""
        return LoadedController(self.exported, _replace(self.params, changes), self.metadata, self.fn)


def _require_flatbuffers():
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        raise ImportError(
            "serialising a jax.export artefact needs the 'flatbuffers' package: pip install flatbuffers"
        ) from None


def export_controller(ctrl, path: str | Path | None = None, *, platforms=("cpu",), extra_meta=None) -> dict[str, Any]:
    """Export the control law of ``ctrl`` (a :class:`tendon_jax.Controller`) to one JSON artefact.

    **Arguments:**

    - ``ctrl``: the controller; its gains and model are written to the metadata and are
      the default parameter input of the exported function.
    - ``path``: where to write the artefact (``None``: only return it).
    - ``platforms``: jax.export lowering platforms (default ``("cpu",)``).
    - ``extra_meta``: optional JSON-able dict stored under ``"meta"``.

    The exported function is ``f(params (9,), q (n,), q_dot (n,)) -> (u (2,), u_raw (2,),
    tau (2,), saturated ())`` in the dtype of the current jax configuration (float64 with
    x64 enabled, else float32). Returns the artefact as a dict.
    """
    import jax
    import jax.numpy as jnp
    from jax import export

    from . import __version__

    _require_flatbuffers()
    n = int(ctrl.n)
    dtype = jnp.result_type(float)
    params = controller_params(ctrl)
    _check_params(params, where="ctrl")

    def f(p, q, q_dot):
        return _flat_law(p, q, q_dot, n=n)

    sd = jax.ShapeDtypeStruct
    exp = export.export(jax.jit(f), platforms=tuple(platforms))(
        sd((len(PARAM_NAMES),), dtype), sd((n,), dtype), sd((n,), dtype)
    )
    blob = base64.b64encode(bytes(exp.serialize())).decode("ascii")
    doc = {
        "format": CONTROLLER_FORMAT,
        "library_version": __version__,
        "jax_version": jax.__version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "n": n,
        "dtype": np.dtype(dtype).name,
        "platforms": list(platforms),
        "param_names": list(PARAM_NAMES),
        "params": _params_to_json(params),
        "units": dict(PARAM_UNITS),
        "inputs": [
            {"name": "params", "shape": [len(PARAM_NAMES)], "layout": list(PARAM_NAMES)},
            {"name": "q", "shape": [n], "unit": "rad", "note": "on the robot q = theta_hat 1_n"},
            {"name": "q_dot", "shape": [n], "unit": "rad/s"},
        ],
        "outputs": [
            {"name": "u", "shape": [2], "unit": "N", "note": "clipped to [0, u_max]"},
            {"name": "u_raw", "shape": [2], "unit": "N"},
            {"name": "tau", "shape": [2], "unit": "N"},
            {"name": "saturated", "shape": [], "dtype": "bool"},
        ],
        "law": _LAW_NOTE,
        "meta": extra_meta or {},
        "exported": blob,
    }
    if path is not None:
        from .io._atomic import write_text_atomic

        write_text_atomic(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")  # never a partial file
    return doc


def read_controller_metadata(path: str | Path) -> dict[str, Any]:
    """The artefact's JSON (with the base64 serialisation under ``"exported"``), checked."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such controller file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict) or doc.get("format") != CONTROLLER_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{path}: format must be {CONTROLLER_FORMAT!r}, got {got!r}")
    for k in ("n", "dtype", "params", "exported"):
        if k not in doc:
            raise ValueError(f"{path}: missing field {k}")
    if list(doc.get("param_names", PARAM_NAMES)) != list(PARAM_NAMES):
        raise ValueError(f"{path}: param_names {doc.get('param_names')} differ from this library's {list(PARAM_NAMES)}")
    n = doc["n"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{path}: n must be an integer >= 1, got {n!r}")
    return doc


def load_controller(path: str | Path, *, backend: str = "jax"):
    """Load an exported controller: ``ctrl(q, q_dot) -> ControllerStep``.

    ``backend="jax"`` (default): the deserialised jax.export function
    (:class:`LoadedController`); ``backend="numpy"``: :class:`NumpyController` with the
    artefact's parameters (imports no jax). Raises ``ValueError`` on a bad file.
    """
    return controller_from_artefact(read_controller_metadata(path), backend=backend, where=str(path))


def controller_from_artefact(doc: dict[str, Any], *, backend: str = "jax", where: str = "artefact"):
    """:func:`load_controller` for an artefact already in memory (the dict of :func:`export_controller`)."""
    if backend not in ("jax", "numpy"):
        raise ValueError(f"backend: must be 'jax' or 'numpy', got {backend!r}")
    path = where
    params = _params_from_json(doc["params"], where=str(path))
    meta = {k: v for k, v in doc.items() if k != "exported"}
    if backend == "numpy":
        return NumpyController(params, int(doc["n"]), meta)
    import jax
    from jax import export

    _require_flatbuffers()
    if doc["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            f"{path}: the controller was exported in float64; enable x64 "
            "(jax.config.update('jax_enable_x64', True)) before loading it"
        )
    try:
        exp = export.deserialize(bytearray(base64.b64decode(doc["exported"])))
    except Exception as e:  # a corrupt blob: name the file, not the flatbuffer internals
        raise ValueError(f"{path}: cannot deserialise the exported function ({type(e).__name__}: {e})") from None
    return LoadedController(exp, params, meta)
