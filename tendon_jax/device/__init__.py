"""The device layer: host side only, never traced.

A device life cycle (:class:`Device`: connect -> enable -> read/write -> disable ->
disconnect, a context manager) with typed :class:`Reading` s; the simulated robot (the
default device); the Dynamixel cable drives and the NDI Aurora tracker (the
``[hardware]`` extra, imported lazily: importing this package never needs them); and
the fixed-rate :class:`ControlLoop` with its safe stop (hold, ramp, disable); and
:class:`ReplayDevice`, a recorded run fed back through the same loop. ``_rigsim.RigSim``
(``tendon-jax rig-sim``) serves the whole rig on pseudo-terminals for the real SDKs, with
the simulated servo (``_xm430``, ``_protocol2``) and tracker (``_ndi``) written from the
vendors' manuals.
"""

from ._aurora import AuroraTracker as AuroraTracker, theta_from_pose as theta_from_pose
from ._base import (
    BusError as BusError,
    Cancelled as Cancelled,
    PositionLimitError as PositionLimitError,
    Device as Device,
    DeviceError as DeviceError,
    DisableError as DisableError,
    LifecycleError as LifecycleError,
    MotorFault as MotorFault,
    MotorStatus as MotorStatus,
    Reading as Reading,
    SensorError as SensorError,
    TensionSensor as TensionSensor,
)
from ._clock import MonotonicClock as MonotonicClock, VirtualClock as VirtualClock
from ._dynamixel import (
    DriveCalibration as DriveCalibration,
    DynamixelCableDrive as DynamixelCableDrive,
    HardwareRig as HardwareRig,
    XM430_W350_TORQUE_CONSTANT as XM430_W350_TORQUE_CONSTANT,
    goal_current_for_tension as goal_current_for_tension,
    check_watchdog as check_watchdog,
    watchdog_for_rate as watchdog_for_rate,
)
from ._loop import (
    FAULTS as FAULTS,
    LOG_COLUMNS as LOG_COLUMNS,
    ControlLoop as ControlLoop,
    LoopSummary as LoopSummary,
    STOP_PHASES as STOP_PHASES,
    SafetyLimits as SafetyLimits,
    read_log as read_log,
    workspace_limit as workspace_limit,
)
from ._ndi import NDISerialTracker as NDISerialTracker
from ._signals import EXIT_CODES as EXIT_CODES, SignalGuard as SignalGuard
from ._replay import ReplayDevice as ReplayDevice
from ._simulated import FAULT_KINDS as FAULT_KINDS, SimFault as SimFault, SimulatedRobot as SimulatedRobot
from ._simulated_rig import SimulatedRig as SimulatedRig
