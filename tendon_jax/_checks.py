"""Host-side argument checks with messages that name the field, its value and what is allowed.

The checks run only on concrete values: inside ``jit``/``vmap`` the values are tracers
and are left to ``eqx.error_if`` in traced code.
"""

from __future__ import annotations

import jax
import numpy as np


def _concrete(value):
    leaves = jax.tree_util.tree_leaves(value)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def _show(arr: np.ndarray) -> str:
    if arr.ndim == 0:
        return repr(float(arr))
    return np.array2string(arr, precision=6, threshold=8)


def check_finite(name: str, value) -> None:
    """Raise ``ValueError`` if ``value`` is concrete and contains NaN or inf."""
    arr = _concrete(value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {_show(arr)}")


def check_positive(name: str, value, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` unless every entry is finite and > 0 (>= 0 if ``allow_zero``)."""
    arr = _concrete(value)
    if arr is None:
        return
    check_finite(name, arr)
    bad = arr < 0 if allow_zero else arr <= 0
    if np.any(bad):
        allowed = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: must be {allowed}, got {_show(arr)}")


def check_range(name: str, value, lo: float, hi: float) -> None:
    """Raise ``ValueError`` unless every entry lies in ``[lo, hi]``."""
    arr = _concrete(value)
    if arr is None:
        return
    check_finite(name, arr)
    if np.any((arr < lo) | (arr > hi)):
        raise ValueError(f"{name}: must lie in [{lo}, {hi}], got {_show(arr)}")


def check_choice(name: str, value, choices) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name}: must be one of {', '.join(map(repr, choices))}, got {value!r}")
