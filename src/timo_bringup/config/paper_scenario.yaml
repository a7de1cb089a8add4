# The paper's scenario (SPEC.md "The paper's scenario"; paper section 4), in the ROS 2
# parameter-file layout.  One file describes a run wherever it runs:
#   timo sim --scenario paper_scenario.yaml --out run.npz           (one process, no ROS)
#   ros2 run timo_sim_node plant_node --ros-args --params-file paper_scenario.yaml
#   ros2 run timo_controller_node controller_node --ros-args --params-file paper_scenario.yaml
# Units are SI.  Every value can be changed here, or on the command line with
#   timo sim --set timo_plant.tip_mass=3.0 --set timo_controller.k5=6.0
# '/**/' makes each section apply in any namespace (-r __ns:=/arm2).
/**/timo_plant:
  ros__parameters:
    # Plant (eqs. 2-7)
    mass_per_length: 0.1        # ρ, kg/m
    tip_mass: 2.0               # M, kg
    length: 1.0                 # l, m
    bending_stiffness: 10.0     # EI, N m²
    rotary_inertia: 1.0         # Iρ, kg m
    tip_inertia: 0.1            # J, kg m²
    hub_inertia: 1.0            # Ih, kg m²
    shear_stiffness: 2.0        # K = kGA, N
    # Discretisation: 20 segments (21 nodes), 38000 steps of 0.5 ms = 19 s
    segments: 20
    time_step: 0.0005           # s
    duration: 19.0              # s, a whole number of control periods
    # Initial state: 'paper' is ω = φ = z/(2l), ω̇ = φ̇ = 0; 'rest' is the straight link
    initial_shape: paper
    initial_hub_angle: 1.1471975511965977   # θ(0) = π/3 + 0.1 rad
    # Disturbances: 'paper' is eqs. (61)-(62), 'zero' none
    disturbance: paper
    # Control period Tc, s: the plant publishes a measurement every Tc and applies the
    # command that answers it (an integer multiple of time_step).
    control_period: 0.0005
    # Profiles ω(z), φ(z) and the energy are recorded every this many control periods.
    profile_decimation: 20

/**/timo_controller:
  ros__parameters:
    # Gains (eqs. 11-13)
    k1: 50.0
    k2: 80.0
    k3: 200.0
    k4: 1.0
    k5: 1.0
    # Adaptation (eqs. 22-24): Γ1 = Γ2 = I (diagonals), leakages χ; observers (25-27): ι
    adaptation_gain1: [1.0, 1.0]
    adaptation_gain2: [1.0, 1.0]
    chi1: 0.01
    chi2: 0.01
    chi3: 0.01
    iota1: 0.01
    iota2: 0.01
    iota3: 0.01
    theta_desired: 1.0471975511965976       # θd = π/3 rad
    # Initial estimates K̂, M̂, EÎ, Ĵ, Îh, D̂1-3
    k_hat0: 0.0
    m_hat0: 0.0
    ei_hat0: 0.0
    j_hat0: 0.0
    ih_hat0: 0.0
    d1_hat0: 0.0
    d2_hat0: 0.0
    d3_hat0: 0.0
    control_period: 0.0005      # s, Tc: the adaptive laws are integrated over it (Euler)
    link_length: 1.0            # l, m: known geometry, used in ẏ(l) = ω̇(l) + l θ̇
    project_inertia_estimates: false   # not in the paper: keep M̂, Ĵ >= 0 (SPEC.md)
