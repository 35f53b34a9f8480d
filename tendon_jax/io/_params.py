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
_TOP_LEVEL = ("format", "robot", "units", "meta")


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
    missing = [f for f in ROBOT_FIELDS if f not in d]
    extra = [f for f in d if f not in ROBOT_FIELDS]
    if missing:
        raise ValueError(f"{where}: missing field(s) {', '.join(missing)}")
    if extra:
        raise ValueError(
            f"{where}: unknown field(s) {', '.join(extra)} (allowed: {', '.join(ROBOT_FIELDS)})"
        )
    kwargs: dict[str, Any] = {}
    for f in _ARRAY_FIELDS:
        v = d[f]
        if not isinstance(v, list) or not all(isinstance(x, (int, float)) for x in v):
            raise ValueError(f"{where}.{f}: expected a list of numbers, got {v!r}")
        kwargs[f] = np.asarray(v, dtype=float)
    for f in _SCALAR_FIELDS:
        v = d[f]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{where}.{f}: expected a finite number, got {v!r}")
        kwargs[f] = float(v)
    for f in _STATIC_FIELDS:
        kwargs[f] = d[f]
    try:
        return Robot(**kwargs)
    except ValueError as e:
        raise ValueError(f"{where}.{e}") from None


def save_params(path: str | Path, robot: Robot, meta: dict[str, Any] | None = None) -> None:
    """Write a params file for ``robot`` (and optional ``meta`` data) to ``path``."""
    doc = {"format": PARAMS_FORMAT, "robot": robot_to_dict(robot), "units": UNITS}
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
