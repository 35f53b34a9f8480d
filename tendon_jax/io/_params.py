"""Params files: the JSON file that every command's ``--params`` reads.

Format (``"format": "tendon_jax.params/1"``)::

    {
      "format": "tendon_jax.params/1",
      "robot": {                       # exactly the fields of tendon_jax.Robot, SI units
        "lengths": [...], "masses": [...], "inertias": [...], "damping": [...],
        "alpha1": 8.6114, "alpha2": 0.001, "g0": 1.2143, "g1_coef": -2.9015,
        "k_spring": 0.0, "potential": "quadratic", "input_model": "per_link"
      },
      "units": {...},                  # optional, informative
      "meta": {...}                    # optional: data it was fitted on, method, uncertainty
    }

Missing or unknown fields are errors that name the field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .._robot import Robot
from ._atomic import write_text_atomic

PARAMS_FORMAT = "tendon_jax.params/1"

_ARRAY_FIELDS = ("lengths", "masses", "inertias", "damping")
_SCALAR_FIELDS = ("alpha1", "alpha2", "g0", "g1_coef", "k_spring")
_STATIC_FIELDS = ("potential", "input_model")
ROBOT_FIELDS = _ARRAY_FIELDS + _SCALAR_FIELDS + _STATIC_FIELDS

UNITS = {
    "lengths": "m",
    "masses": "kg",
    "inertias": "kg m^2",
    "damping": "N m s/rad",
    "alpha1": "N m",
    "alpha2": "N m/rad",
    "g0": "m",
    "g1_coef": "m",
    "k_spring": "N/m",
}
_TOP_LEVEL = ("format", "robot", "units", "meta", "plant", "rig", "length_command", "controller_model", "estimator")
PLANTS = ("tension", "rig")
_CONTROLLER_FIELDS = ("alpha1", "alpha2", "g0", "g1_coef")
_COMMAND_FIELDS = ("k_taut", "L_taut0", "k_diff", "b_diff")


def robot_to_dict(robot: Robot) -> dict[str, Any]:
    """The robot's fields as plain JSON-able Python values (SI units)."""
    out: dict[str, Any] = {}
    for f in _ARRAY_FIELDS:
        out[f] = [float(x) for x in np.asarray(getattr(robot, f))]
    for f in _SCALAR_FIELDS:
        out[f] = float(np.asarray(getattr(robot, f)))
    for f in _STATIC_FIELDS:
        out[f] = getattr(robot, f)
    return out


def robot_from_dict(d: dict[str, Any], *, where: str = "robot") -> Robot:
    """Build a :class:`Robot` from a dict with exactly the fields of ``Robot``.

    Raises ``ValueError`` naming any missing, unknown or malformed field.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected an object with the robot's fields, got {type(d).__name__}")
    exact_fields(d, ROBOT_FIELDS, where)
    kwargs: dict[str, Any] = {}
    for f in _ARRAY_FIELDS:
        v = d[f]
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) for x in v):
            raise ValueError(f"{where}.{f}: expected a list of numbers, got {v!r}")
        kwargs[f] = np.asarray(v, dtype=float)
    for f in _SCALAR_FIELDS:
        kwargs[f] = finite_number(d[f], f"{where}.{f}")
    for f in _STATIC_FIELDS:
        kwargs[f] = d[f]
    try:
        return Robot(**kwargs)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None


def save_params(path: str | Path, robot: Robot, meta: dict[str, Any] | None = None, *, rig=None,
                length_command=None, controller_model: dict[str, float] | None = None, estimator=None) -> None:
    """Write a params file for ``robot`` (and optional ``meta`` data) to ``path``.

    With ``rig`` (a :class:`tendon_jax.RigPlant` whose ``robot`` is ``robot``) the file
    describes the length-driven rig plant (``"plant": "rig"``); ``length_command`` is the
    controller's tension -> length law (:class:`tendon_jax.LengthCommand`) and
    ``controller_model`` the model (alpha1, alpha2, g0, g1_coef) of the controller that ran
    the experiments, the default controller model of every command that reads the file;
    ``estimator`` (:class:`tendon_jax.Estimator`) how that controller estimated the velocity.
    """
    from .._rig import RIG_UNITS, rig_to_dict

    doc: dict[str, Any] = {"format": PARAMS_FORMAT, "plant": "rig" if rig is not None else "tension",
                           "robot": robot_to_dict(robot), "units": dict(UNITS)}
    if rig is not None:
        doc["rig"] = rig_to_dict(rig)
        doc["units"].update(RIG_UNITS)
    if length_command is not None:
        doc["length_command"] = {f: float(getattr(length_command, f)) for f in _COMMAND_FIELDS}
        doc["units"].update({"k_taut": "N/m", "L_taut0": "m", "k_diff": "N/m", "b_diff": "N"})
    if controller_model is not None:
        doc["controller_model"] = {f: float(controller_model[f]) for f in _CONTROLLER_FIELDS}
    if estimator is not None:
        doc["estimator"] = {"velocity_filter": float(estimator.velocity_filter),
                            "damping_scale": float(estimator.damping_scale), "delay": int(estimator.delay),
                            "position_gain": float(estimator.position_gain),
                            "taut_damping": bool(estimator.taut_damping)} | (
            {"tip_reading": estimator.tip_reading} if estimator.tip_reading != "angle" else {})
    if meta is not None:
        doc["meta"] = meta
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")  # a failure leaves the old file whole


def load_params(path: str | Path) -> tuple[Robot, dict[str, Any]]:
    """Read a params file; returns ``(robot, meta)``. Raises ``ValueError`` on a bad file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such params file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object")
    extra = [k for k in doc if k not in _TOP_LEVEL]
    if extra:
        raise ValueError(f"{path}: unknown top-level field(s) {', '.join(extra)} (allowed: {', '.join(_TOP_LEVEL)})")
    if doc.get("format") != PARAMS_FORMAT:
        raise ValueError(f"{path}: format must be {PARAMS_FORMAT!r}, got {doc.get('format')!r}")
    if "robot" not in doc:
        raise ValueError(f"{path}: missing field robot")
    robot = robot_from_dict(doc["robot"], where=f"{path}: robot")
    meta = doc.get("meta", {})
    return robot, meta


class PlantSpec:
    """Everything a params file says about the plant and its controller.

    - ``robot``: the mechanics (:class:`tendon_jax.Robot`);
    - ``rig``: the :class:`tendon_jax.RigPlant` or ``None`` (a tension-input plant);
    - ``length_command``: the controller's tension -> length law or ``None``;
    - ``controller_model``: dict alpha1, alpha2, g0, g1_coef of the controller (default: the robot's);
    - ``estimator``: the controller's :class:`tendon_jax.Estimator` (or ``None``: the paper's);
    - ``meta``: the file's meta data; ``path``.
    """

    def __init__(self, robot, rig, length_command, controller_model, meta, path, estimator=None):
        self.robot, self.rig, self.length_command = robot, rig, length_command
        self.controller_model, self.meta, self.path = controller_model, meta, path
        self.estimator = estimator

    @property
    def tip_reading(self) -> str:
        """How the rig's tracker reads theta (the estimator's :attr:`~tendon_jax.Estimator.tip_reading`;
        ``"angle"`` without an estimator)."""
        return self.estimator.tip_reading if self.estimator is not None else "angle"

    @property
    def plant(self) -> str:
        """``"rig"`` or ``"tension"``."""
        return "rig" if self.rig is not None else "tension"


def exact_fields(d: dict, fields, where: str) -> None:
    """Raise ``ValueError`` naming ``where`` unless ``d`` has exactly ``fields`` (missing ones first)."""
    missing = [f for f in fields if f not in d]
    extra = [f for f in d if f not in fields]
    if missing:
        raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
    if extra:
        raise ValueError(f"{where}: unknown field(s) {', '.join(extra)} (allowed: {', '.join(fields)})")


def finite_number(v, where: str) -> float:
    """``v`` as a float if it is a finite JSON number (not a bool), else ``ValueError`` naming ``where``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _numbers(obj, fields, where):
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: expected an object with {', '.join(fields)}")
    exact_fields(obj, fields, where)
    return {f: finite_number(obj[f], f"{where}.{f}") for f in fields}


def load_plant(path: str | Path) -> PlantSpec:
    """Read a params file with its plant (tension-input or rig); raises ``ValueError`` on a bad file."""
    from .._rig import LengthCommand, rig_from_dict

    robot, meta = load_params(path)
    doc = json.loads(Path(path).read_text())
    plant = doc.get("plant", "tension")
    if plant not in PLANTS:
        raise ValueError(f"{path}: plant must be one of {', '.join(PLANTS)}, got {plant!r}")
    rig = None
    if plant == "rig":
        if "rig" not in doc:
            raise ValueError(f"{path}: plant is 'rig' but the file has no rig section")
        rig = rig_from_dict(robot, doc["rig"], where=f"{path}: rig")
    cmd = None
    if "length_command" in doc:
        c = _numbers(doc["length_command"], _COMMAND_FIELDS, f"{path}: length_command")
        try:
            cmd = LengthCommand(**c)
        except ValueError as e:
            raise ValueError(f"{path}: length_command.{e}") from None
    if rig is not None and cmd is None:
        raise ValueError(f"{path}: a rig plant needs a length_command section (the controller's tension -> length law)")
    model = None
    if "controller_model" in doc:
        model = _numbers(doc["controller_model"], _CONTROLLER_FIELDS, f"{path}: controller_model")
    est = None
    if "estimator" in doc:
        from .._rig import Estimator

        e = doc["estimator"]
        # position_gain, taut_damping and tip_reading are optional (files written before they
        # existed: 0, true and "angle", the paper's law read from the tip angle)
        if not isinstance(e, dict) or sorted(set(e) - {"position_gain", "taut_damping", "tip_reading"}) != [
                "damping_scale", "delay", "velocity_filter"]:
            raise ValueError(f"{path}: estimator: expected exactly velocity_filter, damping_scale, delay "
                             "(and optionally position_gain, taut_damping, tip_reading)")
        if not isinstance(e.get("taut_damping", True), bool):
            raise ValueError(f"{path}: estimator.taut_damping: expected true or false, got {e['taut_damping']!r}")
        if isinstance(e["delay"], bool) or not isinstance(e["delay"], int):
            raise ValueError(f"{path}: estimator.delay: expected an integer >= 0, got {e['delay']!r}")
        fields = tuple(k for k in ("velocity_filter", "damping_scale", "position_gain") if k in e)
        v = _numbers({k: e[k] for k in fields}, fields, f"{path}: estimator")
        try:
            est = Estimator(delay=e["delay"], taut_damping=e.get("taut_damping", True),
                            tip_reading=e.get("tip_reading", "angle"), **v)
        except ValueError as err:
            raise ValueError(f"{path}: estimator.{err}") from None
    return PlantSpec(robot, rig, cmd, model, meta, str(path), est)
