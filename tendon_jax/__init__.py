"""tendon_jax: position-and-stiffness control of antagonistic tendon-driven continuum robots in JAX.

Implements the planar n-link lumped port-Hamiltonian model, the energy-shaping +
damping-injection controller and its simulation (Yi, Fan, Liu, Romero, "Simultaneous
Position-and-Stiffness Control of Underactuated Antagonistic Tendon-Driven Continuum
Robots"), with the paper's errata fixed. SI units throughout (m, kg, N, rad, s).
"""

from ._control import (
    ControlOutput as ControlOutput,
    Controller as Controller,
    closed_loop_stiffness as closed_loop_stiffness,
    control_law as control_law,
    desired_potential as desired_potential,
    desired_potential_gradient as desired_potential_gradient,
    equilibrium_tensions as equilibrium_tensions,
    intended_force as intended_force,
    is_feasible as is_feasible,
    is_globally_convex as is_globally_convex,
    min_feasible_tau2 as min_feasible_tau2,
    model_potential_gradient as model_potential_gradient,
)
from ._dynamics import (
    AbstractTipForce as AbstractTipForce,
    ContactForce as ContactForce,
    StateTipForce as StateTipForce,
    tip_force_at as tip_force_at,
    generalised_force as generalised_force,
    hamiltonian as hamiltonian,
    passive_output as passive_output,
    power as power,
    vector_field as vector_field,
)
from ._robot import (
    Robot as Robot,
    elastic_potential as elastic_potential,
    g1_vector as g1_vector,
    gravitational_potential as gravitational_potential,
    input_matrix as input_matrix,
    input_matrix_tau as input_matrix_tau,
    joint_positions as joint_positions,
    kinetic_energy as kinetic_energy,
    link_angles as link_angles,
    mass_jacobians as mass_jacobians,
    mass_matrix as mass_matrix,
    mass_positions as mass_positions,
    momentum as momentum,
    potential_energy as potential_energy,
    potential_gradient as potential_gradient,
    tau_to_tensions as tau_to_tensions,
    tensions_to_tau as tensions_to_tau,
    tip_jacobian as tip_jacobian,
    tip_pose as tip_pose,
    velocity as velocity,
)
from ._simulate import (
    SolverOptions as SolverOptions,
    Trajectory as Trajectory,
    initial_state as initial_state,
    interpolate_tensions as interpolate_tensions,
    simulate_closed_loop as simulate_closed_loop,
    simulate_open_loop as simulate_open_loop,
    tip_force_history as tip_force_history,
)
from . import io as io

# --- analysis (issue 3) ---
from ._stiffness import (
    Assignability as Assignability,
    Equilibrium as Equilibrium,
    TipStiffness as TipStiffness,
    VirtualStiffness as VirtualStiffness,
    assignability as assignability,
    closed_loop_equilibrium as closed_loop_equilibrium,
    closed_loop_joint_stiffness as closed_loop_joint_stiffness,
    closed_loop_static_force as closed_loop_static_force,
    closed_loop_tensions as closed_loop_tensions,
    closed_loop_tip_stiffness as closed_loop_tip_stiffness,
    fit_kappa as fit_kappa,
    kappa_linearisation as kappa_linearisation,
    open_loop_equilibrium as open_loop_equilibrium,
    open_loop_joint_stiffness as open_loop_joint_stiffness,
    open_loop_static_force as open_loop_static_force,
    open_loop_stiffening as open_loop_stiffening,
    open_loop_stiffness as open_loop_stiffness,
    tip_stiffness as tip_stiffness,
    transverse_direction as transverse_direction,
    transverse_stiffness as transverse_stiffness,
    virtual_stiffness_experiment as virtual_stiffness_experiment,
)
from ._tune import (
    GammaTuning as GammaTuning,
    InfeasibleTargetError as InfeasibleTargetError,
    JointSpec as JointSpec,
    JointTuning as JointTuning,
    KdTuning as KdTuning,
    StepMetrics as StepMetrics,
    smooth_step_metrics as smooth_step_metrics,
    step_metrics as step_metrics,
    stiffness_vs_gamma as stiffness_vs_gamma,
    tune_gamma as tune_gamma,
    tune_joint as tune_joint,
    tune_kd as tune_kd,
)
# --- identification (issue 4) ---
from ._identify import (
    RunBatch as RunBatch,
    StaticFit as StaticFit,
    SteadyStates as SteadyStates,
    TrajectoryFit as TrajectoryFit,
    TrajectorySpec as TrajectorySpec,
    batch_runs as batch_runs,
    fisher_covariance as fisher_covariance,
    fit_static as fit_static,
    fit_trajectory_adam as fit_trajectory_adam,
    fit_trajectory_lm as fit_trajectory_lm,
    leave_one_out as leave_one_out,
    make_spec as make_spec,
    model_robot as model_robot,
    predict_static_theta as predict_static_theta,
    simulate_replay as simulate_replay,
    static_features as static_features,
    static_residual as static_residual,
    steady_states as steady_states,
    trajectory_loss as trajectory_loss,
    trajectory_residuals as trajectory_residuals,
)
# --- sweeps (issue 5) ---
from ._fast import (
    EXP_OPTIONS as EXP_OPTIONS,
    EXP_SAMPLED_FINE as EXP_SAMPLED_FINE,
    EXP_SAMPLED_OPTIONS as EXP_SAMPLED_OPTIONS,
    SAMPLED_OPTIONS as SAMPLED_OPTIONS,
    FastOptions as FastOptions,
    FastTrajectory as FastTrajectory,
    closed_loop_field_fast as closed_loop_field_fast,
    fast_closed_loop as fast_closed_loop,
    mass_matrix_fast as mass_matrix_fast,
    step_times as step_times,
    vector_field_fast as vector_field_fast,
)
from ._sweep import (
    METRICS as SWEEP_METRICS,
    SweepResult as SweepResult,
    initialize_distributed as initialize_distributed,
    parse_range as parse_range,
    plot_heatmap as plot_heatmap,
    sweep as sweep,
)
# --- export/device (issue 6) ---
from ._export import (
    ControllerStep as ControllerStep,
    LoadedController as LoadedController,
    NumpyController as NumpyController,
    export_controller as export_controller,
    load_controller as load_controller,
    numpy_control_law as numpy_control_law,
)

__version__ = "0.1.0"
# --- the rig plant: length-driven elastic cables (issue 11) ---
from ._rig import (
    LengthCommand as LengthCommand,
    Estimator as Estimator,
    PeriodState as PeriodState,
    RigPlant as RigPlant,
    RigTrajectory as RigTrajectory,
    cable_path_change as cable_path_change,
    cable_stretch as cable_stretch,
    cable_tensions as cable_tensions,
    closed_loop_theta as closed_loop_theta,
    commanded_lengths as commanded_lengths,
    control_period as control_period,
    initial_period_state as initial_period_state,
    rig_closed_loop as rig_closed_loop,
    rig_closed_loop_stiffness as rig_closed_loop_stiffness,
    rig_joint_stiffness as rig_joint_stiffness,
    rig_open_loop_stiffness as rig_open_loop_stiffness,
    rig_replay as rig_replay,
    static_residual as rig_static_residual,
    static_tensions as static_tensions,
    static_theta as static_theta,
)
from ._rig_identify import (
    RigData as RigData,
    RigFit as RigFit,
    Structure as Structure,
    cross_validate as cross_validate,
    fit_rig_controller as fit_rig_controller,
    fit_rig as fit_rig,
    load_rig_data as load_rig_data,
    paper_controller as paper_controller,
)
