"""tendon_jax: position-and-stiffness control of antagonistic tendon-driven continuum robots in JAX.

Implements the planar n-link lumped port-Hamiltonian model, the energy-shaping +
damping-injection controller and its simulation (Yi, Fan, Liu, Romero, "Simultaneous
Position-and-Stiffness Control of Underactuated Antagonistic Tendon-Driven Continuum
Robots"), with the paper's errata fixed. SI units throughout (m, kg, N, rad, s).

The public names load on first use (PEP 562 ``__getattr__``, :mod:`tendon_jax._lazy`):
``import tendon_jax`` imports no submodule, and a command that never touches, say, diffrax
never imports it. ``tj.X`` and ``from tendon_jax import X`` work as before; ``__all__`` lists
every name.
"""

from __future__ import annotations

from ._lazy import lazy_exports

__version__ = "0.1.0"

#: module -> the public names it provides (``"public=private"`` where they differ).
_EXPORTS: dict[str, tuple[str, ...]] = {
    "_control": (
        "ControlOutput", "Controller", "closed_loop_stiffness", "control_law", "desired_potential",
        "desired_potential_gradient", "equilibrium_tensions", "intended_force", "is_feasible",
        "is_globally_convex", "min_feasible_tau2", "model_potential_gradient",
    ),
    "_dynamics": (
        "AbstractTipForce", "ContactForce", "StateTipForce", "tip_force_at", "generalised_force",
        "hamiltonian", "passive_output", "power", "vector_field",
    ),
    "_robot": (
        "Robot", "elastic_potential", "g1_vector", "gravitational_potential", "input_matrix",
        "input_matrix_tau", "joint_positions", "kinetic_energy", "link_angles", "mass_jacobians",
        "mass_matrix", "mass_positions", "momentum", "potential_energy", "potential_gradient",
        "tau_to_tensions", "tensions_to_tau", "tip_jacobian", "tip_pose", "velocity",
    ),
    "_simulate": (
        "SolverOptions", "initial_state", "interpolate_tensions",
        "simulate_closed_loop", "simulate_open_loop", "tip_force_history",
    ),
    "_trajectory": ("Trajectory",),
    # --- analysis (issue 3) ---
    "_stiffness": (
        "Assignability", "Equilibrium", "TipStiffness", "VirtualStiffness", "assignability",
        "closed_loop_equilibrium", "closed_loop_joint_stiffness", "closed_loop_static_force",
        "closed_loop_tensions", "closed_loop_tip_stiffness", "fit_kappa", "kappa_linearisation",
        "open_loop_equilibrium", "open_loop_joint_stiffness", "open_loop_static_force",
        "open_loop_stiffening", "open_loop_stiffness", "tip_stiffness", "transverse_direction",
        "transverse_stiffness", "virtual_stiffness_experiment",
    ),
    "_tune": (
        "GammaTuning", "InfeasibleTargetError", "JointSpec", "JointTuning", "KdTuning",
        "StepMetrics", "smooth_step_metrics", "step_metrics", "stiffness_vs_gamma", "tune_gamma",
        "tune_joint", "tune_kd",
    ),
    # --- identification (issue 4) ---
    "_identify": (
        "RunBatch", "StaticFit", "SteadyStates", "TrajectoryFit", "TrajectorySpec", "batch_runs",
        "fisher_covariance", "fit_static", "fit_trajectory_adam", "fit_trajectory_lm",
        "leave_one_out", "make_spec", "model_robot", "predict_static_theta", "simulate_replay",
        "static_features", "static_residual", "steady_states", "trajectory_loss",
        "trajectory_residuals",
    ),
    # --- sweeps (issue 5) ---
    "_fast": (
        "EXP_OPTIONS", "EXP_SAMPLED_FINE", "EXP_SAMPLED_OPTIONS", "SAMPLED_OPTIONS", "FastOptions",
        "FastTrajectory", "closed_loop_field_fast", "fast_closed_loop", "mass_matrix_fast",
        "step_times", "vector_field_fast",
    ),
    "_sweep": (
        "SWEEP_METRICS=METRICS", "SweepResult", "initialize_distributed", "parse_range",
        "plot_heatmap", "sweep",
    ),
    # --- export/device (issue 6) ---
    "_export": (
        "ControllerStep", "LoadedController", "NumpyController", "export_controller",
        "load_controller", "numpy_control_law",
    ),
    # --- the rig plant: length-driven elastic cables (issue 11) ---
    "_rig": (
        "LengthCommand", "Estimator", "PeriodState", "RigPlant", "RigTrajectory",
        "as_run_law", "cable_path_change", "cable_stretch", "cable_tensions", "closed_loop_theta",
        "commanded_lengths", "control_period", "initial_period_state", "rig_closed_loop",
        "friction_slip", "friction_torque", "lead_commands",
        "rig_closed_loop_stiffness", "rig_joint_stiffness", "rig_open_loop_stiffness", "rig_replay",
        "rig_run_metrics", "rig_solver_options",
        "rig_static_residual=static_residual", "static_tensions", "static_tensions_along", "static_theta",
        "tracker_theta", "TIP_READINGS",
    ),
    "_rig_identify": (
        "CrossValidation", "DEFAULT_STRUCTURE", "RigData", "RigFit", "Structure", "compare_structures", "cross_validate",
        "held_out_cost", "held_out_cost_from_full", "held_out_cost_range",
        "fit_rig_controller", "fit_rig", "fit_rig_dynamics", "fit_rig_loop_dynamics", "load_rig_data", "paper_controller",
        "closed_loop_behaviour", "replay_runs", "extrapolation_notes", "runs_start", "transient_samples",
    ),
    "_rig_tune": (
        "RigGammaTuning", "RigKdTuning", "rig_step_metrics", "rig_stiffness_vs_gamma", "tune_gamma_rig", "tune_kd_rig",
    ),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS, ("io",))
