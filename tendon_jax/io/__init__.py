"""Host-side files: params files (JSON) and, later, run files and calibration maps."""

from ._params import (
    PARAMS_FORMAT as PARAMS_FORMAT,
    load_params as load_params,
    robot_from_dict as robot_from_dict,
    robot_to_dict as robot_to_dict,
    save_params as save_params,
)
# --- runs and calibration (issue 4) ---
