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
)

# --- analysis (issue 3) ---
# --- identification (issue 4) ---
# --- export/device (issue 6) ---

__version__ = "0.1.0"
