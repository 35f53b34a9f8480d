"""Run files: measured (or logged) regulation runs, loaded and validated on the host.

A run file is a CSV with a header row and at least the columns

    time_s, theta_deg, L1_mm, L2_mm

(the paper's format: time [s], the estimated common link angle theta [deg], the two
commanded cable lengths [mm], in the DATA's cable labels). Extra columns are allowed
and ignored, so a run logged by this library's hardware loop is read as long as it
carries those four columns; lines starting with ``#`` are comments.

The loader converts once to SI (s, rad, m) and rejects malformed files with a message
that names the file, the column and the row: missing columns, non-numeric cells, NaN
or inf, non-increasing time, too few rows, and the unit mistakes that can be detected
(radians in ``theta_deg``, metres in ``L*_mm``).

Cable labels are NOT remapped here: ``lengths[:, 0]`` is the data's L1 and
``lengths[:, 1]`` the data's L2. The mapping to the model's cables lives in
:mod:`tendon_jax.io._calibration` (data cable 2 = model cable 1).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

RUN_COLUMNS = ("time_s", "theta_deg", "L1_mm", "L2_mm")

#: Fewer rows than this cannot hold a transient and a steady-state window.
MIN_ROWS = 10

#: |L1 - L2| / |theta| above this [mm per deg] is geometrically impossible for a
#: tendon-driven section (it would need a cable offset of metres): the theta column
#: is then in radians. For OctRobot-I the ratio is ~4.5 mm/deg (~260 mm/rad).
MAX_MM_PER_DEG = 50.0


@dataclasses.dataclass(frozen=True)
class Run:
    """A measured run, in SI units.

    - ``t``: ``(T,)`` time stamps [s], strictly increasing;
    - ``theta``: ``(T,)`` common link angle theta [rad] (all q_i equal);
    - ``lengths``: ``(T, 2)`` commanded cable lengths [m] in the data's labels
      (column 0 = L1, column 1 = L2);
    - ``name``: a label (the file stem);
    - ``path``: the file it came from (or ``None``).
    """

    t: np.ndarray
    theta: np.ndarray
    lengths: np.ndarray
    name: str = "run"
    path: str | None = None

    def __post_init__(self):
        t = np.asarray(self.t, float)
        theta = np.asarray(self.theta, float)
        lengths = np.asarray(self.lengths, float)
        if t.ndim != 1:
            raise ValueError(f"{self.name}: t must be 1-d, got shape {t.shape}")
        if theta.shape != t.shape:
            raise ValueError(f"{self.name}: theta has shape {theta.shape}, expected {t.shape}")
        if lengths.shape != t.shape + (2,):
            raise ValueError(f"{self.name}: lengths has shape {lengths.shape}, expected {t.shape + (2,)}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "lengths", lengths)

    @property
    def theta_deg(self) -> np.ndarray:
        return np.degrees(self.theta)

    def window(self, t0: float = 4.0, t1: float = 8.0) -> np.ndarray:
        """Boolean mask of the samples with ``t0 <= t <= t1`` [s] (the paper's I_s = [4, 8] s)."""
        return (self.t >= t0) & (self.t <= t1)

    def steady_state(self, t0: float = 4.0, t1: float = 8.0) -> tuple[float, float, int]:
        """Mean and standard deviation of theta [rad] over ``t0 <= t <= t1``, and the sample count.

        Raises ``ValueError`` if the window holds fewer than 3 samples.
        """
        m = self.window(t0, t1)
        k = int(m.sum())
        if k < 3:
            raise ValueError(
                f"{self.name}: the steady-state window [{t0}, {t1}] s holds {k} samples "
                f"(run spans {self.t[0]:.3g}..{self.t[-1]:.3g} s); need >= 3"
            )
        return float(self.theta[m].mean()), float(self.theta[m].std(ddof=1)), k


def _fail(where: str, msg: str):
    raise ValueError(f"{where}: {msg}")


def validate_run(run: Run, *, min_rows: int = MIN_ROWS, check_units: bool = True) -> Run:
    """Check a :class:`Run` (finite, increasing time, enough rows, plausible units); return it."""
    where = run.path or run.name
    if run.t.shape[0] < min_rows:
        _fail(where, f"{run.t.shape[0]} data rows, need at least {min_rows}")
    for col, arr in (("time_s", run.t), ("theta_deg", run.theta), ("L1_mm", run.lengths[:, 0]), ("L2_mm", run.lengths[:, 1])):
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argmax(bad))
            _fail(where, f"column {col}: non-finite value {arr[i]!r} at data row {i + 1}")
    dt = np.diff(run.t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0))
        _fail(
            where,
            f"column time_s: time must be strictly increasing, but row {i + 2} has t = {run.t[i + 1]!r} "
            f"after t = {run.t[i]!r} at row {i + 1}",
        )
    if check_units:
        length_mm = 1e3 * run.lengths
        if np.nanmax(np.abs(length_mm)) < 5.0:
            _fail(
                where,
                f"columns L1_mm, L2_mm: cable lengths peak at {np.max(np.abs(length_mm)):.4g} mm; "
                "that looks like metres, not millimetres",
            )
        theta_deg = np.degrees(run.theta)
        peak_theta = float(np.max(np.abs(theta_deg)))
        if peak_theta > 180.0:
            _fail(where, f"column theta_deg: |theta| reaches {peak_theta:.4g} deg, outside [-180, 180]")
        dl = length_mm[:, 0] - length_mm[:, 1]
        peak_dl = float(np.max(np.abs(dl - dl[0])))
        if peak_dl > 5.0 and peak_theta < 2.0 and peak_dl / max(peak_theta, 1e-12) > MAX_MM_PER_DEG:
            _fail(
                where,
                f"column theta_deg: theta peaks at {peak_theta:.4g} while the cable length difference "
                f"changes by {peak_dl:.4g} mm ({peak_dl / peak_theta:.4g} mm per unit, more than "
                f"{MAX_MM_PER_DEG:g} mm/deg is geometrically impossible): theta looks like radians, "
                "not degrees (pass check_units=False to load it anyway)",
            )
    return run


def read_run(
    path: str | Path, *, name: str | None = None, min_rows: int = MIN_ROWS, check_units: bool = True
) -> Run:
    """Load and validate a run file (``time_s, theta_deg, L1_mm, L2_mm``, extra columns ignored).

    Returns a :class:`Run` in SI units (s, rad, m). Raises ``ValueError`` naming the file,
    the column and the row for: a missing file, missing columns, a non-numeric cell, NaN/inf,
    non-increasing time, fewer than ``min_rows`` rows, and (``check_units``) radians in the
    degree column or metres in the millimetre columns.
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        _fail(where, "no such run file")
    with path.open(newline="") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        _fail(where, "empty file (expected a header row " + ", ".join(RUN_COLUMNS) + ")")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    missing = [c for c in RUN_COLUMNS if c not in header]
    if missing:
        hint = ""
        if "theta_rad" in header and "theta_deg" in missing:
            hint = " (found theta_rad: convert to degrees; the run format stores theta in degrees)"
        _fail(where, f"missing column(s) {', '.join(missing)}; found {', '.join(header)}{hint}")
    idx = [header.index(c) for c in RUN_COLUMNS]
    rows = []
    for r, row in enumerate(reader, start=1):
        if len(row) < len(header):
            _fail(where, f"data row {r} has {len(row)} cells, the header has {len(header)}")
        vals = []
        for c, j in zip(RUN_COLUMNS, idx):
            cell = row[j].strip()
            try:
                v = float(cell)
            except ValueError:
                _fail(where, f"column {c}: data row {r} holds {cell!r}, not a number")
            if math.isnan(v) or math.isinf(v):
                _fail(where, f"column {c}: non-finite value {cell!r} at data row {r}")
            vals.append(v)
        rows.append(vals)
    if len(rows) < min_rows:
        _fail(where, f"{len(rows)} data rows, need at least {min_rows}")
    a = np.asarray(rows, float)
    run = Run(
        t=a[:, 0],
        theta=np.radians(a[:, 1]),
        lengths=1e-3 * a[:, 2:4],
        name=name if name is not None else path.stem,
        path=where,
    )
    return validate_run(run, min_rows=min_rows, check_units=check_units)


def write_run(path: str | Path, run: Run) -> None:
    """Write a run in the run-file format (``time_s, theta_deg, L1_mm, L2_mm``)."""
    from ._atomic import atomic_write

    with atomic_write(path, "w", newline="") as fh:  # a failure leaves no partial file
        w = csv.writer(fh)
        w.writerow(RUN_COLUMNS)
        for t, th, (l1, l2) in zip(run.t, np.degrees(run.theta), 1e3 * run.lengths):
            w.writerow([repr(float(t)), repr(float(th)), repr(float(l1)), repr(float(l2))])
