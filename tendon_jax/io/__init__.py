"""Host-side files: params files (JSON) and, later, run files and calibration maps."""

from ._params import (
    PARAMS_FORMAT as PARAMS_FORMAT,
    PlantSpec as PlantSpec,
    load_params as load_params,
    load_plant as load_plant,
    robot_from_dict as robot_from_dict,
    robot_to_dict as robot_to_dict,
    save_params as save_params,
)
# --- runs and calibration (issue 4) ---
from ._calibration import (
    CableCalibration as CableCalibration,
    check_cable_mapping as check_cable_mapping,
    fit_calibration as fit_calibration,
    paper_difference_tensions as paper_difference_tensions,
    paper_hooke_calibration as paper_hooke_calibration,
)
from ._runs import (
    RUN_COLUMNS as RUN_COLUMNS,
    Run as Run,
    read_run as read_run,
    validate_run as validate_run,
    write_run as write_run,
)
