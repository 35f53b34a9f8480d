"""Host-side files: params files (JSON), run files and calibration maps (each loaded on first use)."""

from __future__ import annotations

from .._lazy import lazy_exports

_EXPORTS: dict[str, tuple[str, ...]] = {
    "_params": ("PARAMS_FORMAT", "PlantSpec", "load_params", "load_plant", "robot_from_dict", "robot_to_dict",
                "save_params"),
    # --- runs and calibration (issue 4) ---
    "_calibration": ("CableCalibration", "check_cable_mapping", "fit_calibration", "paper_difference_tensions",
                     "paper_hooke_calibration"),
    "_runs": ("RUN_COLUMNS", "Run", "read_run", "validate_run", "write_run"),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
