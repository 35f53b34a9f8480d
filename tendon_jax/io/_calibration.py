"""Cable length -> tension calibration, fitted from the calibration CSVs.

On the robot the motors track commanded cable LENGTHS; the tensions the model needs
are read through a static calibration measured with force sensors (paper Sec. 6.1,
fig. ``lvsf``). Two files come with the paper:

- ``calibration_u2_vs_L2.csv`` (``L2_mm, u2_N``): the shortened cable's tension;
  published fit u2 = -0.4364 L2 + 111.0;
- ``calibration_tau1_vs_dL.csv`` (``dL_mm, tau1_N``): the tension difference
  tau1 = u1 - u2 against dL = L1 - L2; published fit tau1 = -0.2238 dL + 0.5622.

**Why the two published fits disagree by ~2x** (evidence, see :func:`fit_calibration`'s
report and ``experiments/identify_paper.py``): the two files are the SAME 45 samples
(15 configurations x 3 repeats). Row for row, the within-configuration deviations of
tau1 and u2 are anti-correlated with correlation -0.99 and slope -0.98, i.e. tau1 moves
exactly as -u2 does. Pairing the rows gives the other cable: L1 = L2 + dL and
u1 = tau1 + u2. In that experiment L2 was shortened by s and L1 lengthened by ~s
(s = 1.9 .. 30 mm), and u1 stays at 1.5 .. 2.2 N over the whole range: the lengthened
cable does not unload along a Hooke line, it keeps a small residual tension. So
tau1 = u1 - u2 changes only through u2, by k * s = k * dL / 2 (with k = 0.436 N/mm per
cable): the difference slope is half the per-cable slope (0.436 * 0.52 = 0.227, the
published 0.2238). A per-cable Hooke law applied to BOTH cables (u = a - k L) would also
predict the lengthened cable going slack at ~254 mm, which the data contradict.

The calibration chosen here is therefore per cable and two-branched:

    u(L) = max(a - k L, b + m L)

with the taut branch (a, k) fitted on the shortened cable (``L2, u2``) and the slack
branch (b, m) fitted on the lengthened cable (``L1 = L2 + dL, u1 = tau1 + u2``). The
regulation runs confirm it: in the K_d = 10 run L1 overshoots by 13 mm at t ~ 1 s while
theta does not respond (the difference fit would predict a 3 N torque jump).

**Cable labels.** Data cable 2 is the one shortened during a positive bend (in every
regulation run with theta > 0 at rest, L2 < L1), and in the model cable 1 bends
towards +theta (``tj.input_matrix`` column 0). So data cable 2 = model cable 1 and data
cable 1 = model cable 2: :meth:`CableCalibration.tensions` returns MODEL-labelled
tensions ``(u1, u2) = (u(L2_data), u(L1_data))``. :func:`check_cable_mapping` asserts it
on runs.

Units: lengths in m and tensions in N inside (the files are in mm and N).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

U2_FILE = "calibration_u2_vs_L2.csv"
TAU1_FILE = "calibration_tau1_vs_dL.csv"

#: The paper's published Hooke fits (fig. lvsf), in the files' units (mm, N).
PAPER_U2_SLOPE_N_PER_MM = -0.4364
PAPER_U2_INTERCEPT_N = 111.0
PAPER_TAU1_SLOPE_N_PER_MM = -0.2238
PAPER_TAU1_INTERCEPT_N = 0.5622

#: model cable i is driven by data column MODEL_OF_DATA[i]: data cable 2 = model cable 1.
MODEL_OF_DATA = (1, 0)


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


class CableCalibration(eqx.Module):
    """Per-cable length -> tension map u(L) = max(a - k L, b + m L) [N], L in m.

    - ``taut_intercept`` a [N], ``taut_slope`` k [N/m] (> 0: shortening tightens);
    - ``slack_intercept`` b [N], ``slack_slope`` m [N/m]: the residual tension of a
      lengthened cable;
    - ``model_of_data``: static, which data column drives model cable 1 and 2
      (default ``(1, 0)``: data cable 2 = model cable 1).

    Pure and jit-able; the same law is used for both cables (each cable is only used
    in the regime where it was calibrated: the shortened data cable 2 on the taut
    branch, the lengthened data cable 1 on the slack branch).
    """

    taut_intercept: Float[Array, ""] = eqx.field(converter=_f)
    taut_slope: Float[Array, ""] = eqx.field(converter=_f)
    slack_intercept: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    slack_slope: Float[Array, ""] = eqx.field(converter=_f, default=0.0)
    model_of_data: tuple[int, int] = eqx.field(static=True, default=MODEL_OF_DATA)

    def __check_init__(self):
        if sorted(self.model_of_data) != [0, 1]:
            raise ValueError(f"model_of_data: must be (1, 0) or (0, 1), got {self.model_of_data!r}")
        for f in ("taut_intercept", "taut_slope", "slack_intercept", "slack_slope"):
            v = np.asarray(getattr(self, f)) if not _is_tracer(getattr(self, f)) else None
            if v is not None and not np.all(np.isfinite(v)):
                raise ValueError(f"{f}: must be finite, got {v!r}")

    def tension(self, length: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
        """Tension of one cable [N] at commanded length ``length`` [m] (any shape)."""
        length = jnp.asarray(length)
        taut = self.taut_intercept - self.taut_slope * length
        slack = self.slack_intercept + self.slack_slope * length
        return jnp.maximum(taut, slack)

    def tensions(self, lengths: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
        """MODEL-labelled tensions ``(u1, u2)`` [N] from DATA-labelled lengths ``(L1, L2)`` [m]."""
        lengths = jnp.asarray(lengths)
        i, j = self.model_of_data
        return jnp.stack([self.tension(lengths[..., i]), self.tension(lengths[..., j])], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able description (SI units), for a params file's ``meta``."""
        return {
            "law": "u(L) = max(taut_intercept - taut_slope * L, slack_intercept + slack_slope * L)",
            "taut_intercept_N": float(self.taut_intercept),
            "taut_slope_N_per_m": float(self.taut_slope),
            "slack_intercept_N": float(self.slack_intercept),
            "slack_slope_N_per_m": float(self.slack_slope),
            "model_of_data": list(self.model_of_data),
            "labels": "model cable 1 = data cable 2 (the cable shortened for theta > 0)"
            if tuple(self.model_of_data) == (1, 0) else "model cable 1 = data cable 1",
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CableCalibration":
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming a missing field."""
        keys = ("taut_intercept_N", "taut_slope_N_per_m", "slack_intercept_N", "slack_slope_N_per_m")
        if not isinstance(d, dict):
            raise ValueError(f"calibration: expected an object, got {type(d).__name__}")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"calibration: missing field(s) {', '.join(missing)}")
        return cls(
            d["taut_intercept_N"], d["taut_slope_N_per_m"], d["slack_intercept_N"], d["slack_slope_N_per_m"],
            model_of_data=tuple(int(x) for x in d.get("model_of_data", MODEL_OF_DATA)),
        )


def _is_tracer(x):
    import jax

    return isinstance(x, jax.core.Tracer)


def paper_hooke_calibration() -> CableCalibration:
    """The paper's u2 fit applied to both cables, clipped at zero: u = max(111.0 - 0.4364 L[mm], 0)."""
    return CableCalibration(PAPER_U2_INTERCEPT_N, -PAPER_U2_SLOPE_N_PER_MM * 1e3, 0.0, 0.0)


def paper_difference_tensions(lengths: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
    """Model tensions from the paper's difference fit alone (for comparison only).

    tau1_data = -0.2238 dL + 0.5622 with dL = L1 - L2 [mm]; model tau1 = -tau1_data
    (labels swapped), put on the pulling cable with the other one at zero:
    u = (max(tau1, 0), max(-tau1, 0)) [N]. ``lengths`` in m, data labels.
    """
    lengths = jnp.asarray(lengths)
    dl_mm = 1e3 * (lengths[..., 0] - lengths[..., 1])
    tau1 = -(PAPER_TAU1_SLOPE_N_PER_MM * dl_mm + PAPER_TAU1_INTERCEPT_N)
    return jnp.stack([jnp.maximum(tau1, 0.0), jnp.maximum(-tau1, 0.0)], axis=-1)


def _read_two_columns(path: Path, cols: tuple[str, str]) -> np.ndarray:
    return read_columns(path, cols, min_rows=4, kind="calibration file")


def read_columns(path, cols: tuple[str, ...], *, min_rows: int = 1, kind: str = "file") -> np.ndarray:
    """The named numeric columns of a CSV file (``#`` lines skipped), shape ``(rows, len(cols))``.

    Raises ``ValueError`` naming the file and the missing column, the bad row, or too few rows.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such {kind}")
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in cols if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; found {', '.join(header)}")
    idx = [header.index(c) for c in cols]
    out = []
    for r, row in enumerate(rows[1:], start=1):
        try:
            vals = [float(row[j]) for j in idx]
        except (ValueError, IndexError):
            raise ValueError(f"{path}: data row {r} is not numeric in {', '.join(cols)}") from None
        if not all(np.isfinite(vals)):
            raise ValueError(f"{path}: data row {r} has a non-finite value")
        out.append(vals)
    if len(out) < min_rows:
        raise ValueError(f"{path}: {len(out)} data rows, need at least {min_rows}")
    return np.asarray(out)


def _line(x, y):
    """Least-squares line y = c0 + c1 x with standard errors and residual std."""
    a = np.stack([np.ones_like(x), x], 1)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ coef
    dof = max(len(x) - 2, 1)
    s2 = float(res @ res) / dof
    cov = s2 * np.linalg.inv(a.T @ a)
    return coef, np.sqrt(np.diag(cov)), float(np.sqrt(s2))


def fit_calibration(directory: str | Path) -> tuple[CableCalibration, dict[str, Any]]:
    """Fit the two-branch per-cable calibration from the two calibration CSVs in ``directory``.

    Returns ``(calibration, report)``. The report (JSON-able, file units mm and N) holds
    the refitted published lines, the evidence that the files are paired (within-
    configuration correlation of the tau1 and u2 deviations), the fitted branches with
    standard errors and residual std, the slope ratio it predicts, and the length ranges
    covered (tensions outside them are extrapolated).

    Raises ``ValueError`` if a file is missing or malformed, or if the two files cannot
    be paired row by row (different row counts).
    """
    directory = Path(directory)
    a = _read_two_columns(directory / U2_FILE, ("L2_mm", "u2_N"))
    b = _read_two_columns(directory / TAU1_FILE, ("dL_mm", "tau1_N"))
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"{directory}: {U2_FILE} has {a.shape[0]} rows and {TAU1_FILE} {b.shape[0]}; the "
            "two-branch calibration pairs them row by row (same experiment), so they must match"
        )
    l2, u2 = a[:, 0], a[:, 1]
    dl, tau1 = b[:, 0], b[:, 1]
    l1, u1 = l2 + dl, tau1 + u2
    u2_line, u2_se, u2_sd = _line(l2, u2)
    tau_line, tau_se, tau_sd = _line(dl, tau1)
    slack_line, slack_se, slack_sd = _line(l1, u1)
    # pairing evidence: deviations from each configuration's mean (configs = equal L2 to 0.1 mm)
    keys = np.round(l2, 1)
    groups = {k: np.flatnonzero(keys == k) for k in np.unique(keys)}
    du2 = np.concatenate([u2[g] - u2[g].mean() for g in groups.values()])
    dtau = np.concatenate([tau1[g] - tau1[g].mean() for g in groups.values()])
    corr = float(np.corrcoef(du2, dtau)[0, 1]) if np.std(du2) > 0 and np.std(dtau) > 0 else float("nan")
    slope_dev = float(np.polyfit(du2, dtau, 1)[0]) if np.std(du2) > 0 else float("nan")
    # how dL splits between the cables: dL2/d(dL) = -share, dL1/d(dL) = 1 - share
    share = float(-np.polyfit(dl, l2, 1)[0])
    predicted = float(slack_line[1] * (1.0 - share) + u2_line[1] * share)
    cal = CableCalibration(
        taut_intercept=u2_line[0],
        taut_slope=-u2_line[1] * 1e3,
        slack_intercept=slack_line[0],
        slack_slope=slack_line[1] * 1e3,
    )
    report = {
        "files": [str(directory / U2_FILE), str(directory / TAU1_FILE)],
        "n_rows": int(a.shape[0]),
        "published": {
            "u2_vs_L2": {"slope_N_per_mm": PAPER_U2_SLOPE_N_PER_MM, "intercept_N": PAPER_U2_INTERCEPT_N},
            "tau1_vs_dL": {"slope_N_per_mm": PAPER_TAU1_SLOPE_N_PER_MM, "intercept_N": PAPER_TAU1_INTERCEPT_N},
        },
        "refit": {
            "u2_vs_L2": {"slope_N_per_mm": float(u2_line[1]), "slope_se": float(u2_se[1]),
                          "intercept_N": float(u2_line[0]), "residual_sd_N": u2_sd},
            "tau1_vs_dL": {"slope_N_per_mm": float(tau_line[1]), "slope_se": float(tau_se[1]),
                            "intercept_N": float(tau_line[0]), "residual_sd_N": tau_sd},
        },
        "pairing": {
            "within_config_corr_tau1_u2": corr,
            "within_config_slope_tau1_on_u2": slope_dev,
            "meaning": "tau1 deviations mirror -u2 deviations: the two files are the same samples",
        },
        "lengthened_cable": {
            "u1_N_min": float(u1.min()), "u1_N_max": float(u1.max()),
            "slope_N_per_mm": float(slack_line[1]), "slope_se": float(slack_se[1]),
            "intercept_N": float(slack_line[0]), "residual_sd_N": slack_sd,
            "L1_mm_range": [float(l1.min()), float(l1.max())],
        },
        "shortened_cable": {
            "slope_N_per_mm": float(u2_line[1]), "residual_sd_N": u2_sd,
            "L2_mm_range": [float(l2.min()), float(l2.max())],
        },
        "explanation": {
            "shortened_share_of_dL": share,
            "predicted_difference_slope_N_per_mm": predicted,
            "observed_difference_slope_N_per_mm": float(tau_line[1]),
        },
        "calibration": cal.to_dict(),
    }
    return cal, report


def check_cable_mapping(
    theta_ss: Float[ArrayLike, " k"], lengths_ss: Float[ArrayLike, "k 2"], model_of_data=MODEL_OF_DATA
) -> None:
    """Assert from steady states that the model's cable 1 is the data cable shortened for theta > 0.

    ``theta_ss`` [rad] and DATA-labelled ``lengths_ss`` [m] at rest. With the mapping,
    model cable 1 must be the shorter cable whenever theta > 0 (and the longer one for
    theta < 0). Raises ``ValueError`` naming the first run that contradicts it.
    """
    theta = np.asarray(theta_ss, float)
    lengths = np.asarray(lengths_ss, float)
    i, j = model_of_data
    for k, (th, ll) in enumerate(zip(theta, lengths)):
        if abs(th) < np.radians(0.5):
            continue
        if np.sign(ll[j] - ll[i]) != np.sign(th):
            raise ValueError(
                f"run {k}: theta = {np.degrees(th):.3g} deg but data cable {i + 1} (model cable 1) is "
                f"{'longer' if ll[i] > ll[j] else 'shorter'} than data cable {j + 1}: the cable mapping "
                f"model_of_data = {tuple(model_of_data)} contradicts the data"
            )
