# A "real arm" as most arms give their data (issue 24): the twin with hidden plant parameters,
# no actuator model (so no applied_command: the bag holds boundary_state, command and clock),
# noise on some channels and none on the others, a biased tip slope and a quantised hub angle.
#   timo twin --scenario truth_arm_command.yaml --layout processes &
#   timo record --topics boundary_state command clock --out bags/arm_command
#   timo calibrate bags/arm_command --params <the seven and the biases> --out DIR
# The seven physical parameters are those of truth_arm.yaml (drawn within ±30 % of the
# paper's); the calibration starts from the paper's values and must find them.
/**/timo_plant:
  ros__parameters:
    mass_per_length: 0.0868046    # ρ, kg/m     (paper 0.1: −13.2 %)
    tip_mass: 1.95338             # M, kg       (paper 2.0: −2.3 %)
    bending_stiffness: 7.73032    # EI, N m²    (paper 10.0: −22.7 %)
    rotary_inertia: 1.01357       # Iρ, kg m    (paper 1.0: +1.4 %)
    tip_inertia: 0.0945501        # J, kg m²    (paper 0.1: −5.4 %)
    hub_inertia: 0.742984         # Ih, kg m²   (paper 1.0: −25.7 %)
    shear_stiffness: 1.51876      # K, N        (paper 2.0: −24.1 %)
    # sensor: white noise on five channels, the other five exact (float64 as integrated)
    noise_hub_angle: 2.0e-4                  # rad
    noise_tip_deflection: 1.0e-4             # m
    noise_tip_slope_rate: 1.0e-2             # 1/s
    noise_tip_rotation: 1.0e-4               # rad
    noise_tip_rotation_rate: 1.0e-3          # rad/s
    bias_tip_slope: 1.0e-3                   # 1 (a strain gauge's offset)
    quantisation_hub_angle: 1.220703125e-4   # rad: 2^-13, a 15.6-bit encoder turn
    noise_seed: 1
