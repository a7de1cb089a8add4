"""Field orders shared by the plant, the controller, the recorder and the tests.

This module imports nothing from ROS: the numerical cores use it to agree on what the
position of each number in a measurement or command vector means, and the message converters
(``timo_msgs_py.convert``) use the same tuples to label those numbers on the wire.

Boundary measurement (SPEC.md, "The controller knows only ..."), a float64 vector of length 10:
pairs (value, time derivative) for five boundary quantities, in this order::

    0 hub_angle               θ          rad      1 hub_angle_rate              θ̇       rad/s
    2 tip_deflection          ω(l)       m        3 tip_deflection_rate         ω̇(l)    m/s
    4 tip_slope               ω'(l)      1        5 tip_slope_rate              ω̇'(l)   1/s
    6 tip_rotation            φ(l)       rad      7 tip_rotation_rate           φ̇(l)    rad/s
    8 tip_rotation_slope      φ'(l)      rad/m    9 tip_rotation_slope_rate     φ̇'(l)   rad/(m s)

Shadow residual (``residual`` of a plant in ``mode: shadow``), :data:`RESIDUAL_FIELDS`, 31 values:
the residual measured − predicted of each measured channel (its unit), the same normalised by
its predicted standard deviation (1), the normalised innovation squared νᵀS⁻¹ν of all ten (1),
and each channel's CUSUM statistic (1).

Command, a float64 vector of length 3: ``u`` (tip force, N, eq. 11), ``γ1`` (hub torque, N m,
eq. 12), ``γ2`` (tip torque, N m, eq. 13).
"""
from __future__ import annotations

#: The five boundary quantities; in a sensor_msgs/JointState each is one named entry with
#: position = value and velocity = time derivative.
BOUNDARY_QUANTITIES: tuple[str, ...] = (
    'hub_angle', 'tip_deflection', 'tip_slope', 'tip_rotation', 'tip_rotation_slope',
)
#: Flat order of the measurement vector: value, rate, value, rate, ...
MEASUREMENT_FIELDS: tuple[str, ...] = tuple(
    name for q in BOUNDARY_QUANTITIES for name in (q, q + '_rate'))
MEASUREMENT_SIZE = len(MEASUREMENT_FIELDS)

HUB_ANGLE, HUB_ANGLE_RATE = 0, 1
TIP_DEFLECTION, TIP_DEFLECTION_RATE = 2, 3
TIP_SLOPE, TIP_SLOPE_RATE = 4, 5
TIP_ROTATION, TIP_ROTATION_RATE = 6, 7
TIP_ROTATION_SLOPE, TIP_ROTATION_SLOPE_RATE = 8, 9

#: Entries of the shadow twin's ``residual`` (position = value): ν_i = measured − predicted of
#: each channel (its unit), z_i = ν_i / √S_ii (``<channel>_normalised``), the normalised
#: innovation squared νᵀS⁻¹ν of the ten (``nis``), and the CUSUM g_i (``<channel>_cusum``) of
#: :mod:`timo_sim_node.core.shadow`.
RESIDUAL_FIELDS: tuple[str, ...] = (
    *MEASUREMENT_FIELDS, *(f'{name}_normalised' for name in MEASUREMENT_FIELDS), 'nis',
    *(f'{name}_cusum' for name in MEASUREMENT_FIELDS))
RESIDUAL_SIZE = len(RESIDUAL_FIELDS)

#: Command vector order (u, γ1, γ2).
COMMAND_FIELDS: tuple[str, ...] = ('tip_force', 'hub_torque', 'tip_torque')
COMMAND_SIZE = len(COMMAND_FIELDS)
TIP_FORCE, HUB_TORQUE, TIP_TORQUE = 0, 1, 2

#: Disturbance vector order (d1, d2, d3): d1 acts with u, d2 with γ2, d3 with γ1 (eqs. 5-7).
DISTURBANCE_FIELDS: tuple[str, ...] = ('tip_force', 'tip_torque', 'hub_torque')

#: Plant parameters a realism event may change during a run (``events`` topic entries, in this
#: order; the grid, the step and the hub clamp stay): see ``timo_sim_node.core.realism``.
EVENT_PARAMETERS: tuple[str, ...] = (
    'mass_per_length', 'tip_mass', 'bending_stiffness', 'rotary_inertia', 'tip_inertia',
    'hub_inertia', 'shear_stiffness', 'disturbance_scale')
