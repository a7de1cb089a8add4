# A "real arm" for the calibration's truth test (README, "Calibrating the twin to an arm"): the
# twin itself with hidden plant parameters and the realism options a real arm has.
#   timo twin --scenario truth_arm.yaml --record bags/arm
#   timo twin --scenario truth_arm.yaml --set timo_plant.noise_seed=2 --record bags/arm_holdout
#   timo calibrate bags/arm --holdout bags/arm_holdout --params <keys> --out bags/arm_calibration
# The seven physical parameters were drawn once, each uniformly within ±30 % of the paper's
# (numpy default_rng(20), in the order below; 6 significant digits kept): the calibration
# starts from the paper's values and must find these.  Every key not given keeps the paper's
# value (paper_scenario.yaml), the controller's gains included.
/**/timo_plant:
  ros__parameters:
    mass_per_length: 0.0868046    # ρ, kg/m     (paper 0.1: −13.2 %)
    tip_mass: 1.95338             # M, kg       (paper 2.0: −2.3 %)
    bending_stiffness: 7.73032    # EI, N m²    (paper 10.0: −22.7 %)
    rotary_inertia: 1.01357       # Iρ, kg m    (paper 1.0: +1.4 %)
    tip_inertia: 0.0945501        # J, kg m²    (paper 0.1: −5.4 %)
    hub_inertia: 0.742984         # Ih, kg m²   (paper 1.0: −25.7 %)
    shear_stiffness: 1.51876      # K, N        (paper 2.0: −24.1 %)
    # actuators: a first-order lag of 2 ms on each input (applied_command records a(t_k))
    tip_force_time_constant: 0.002
    hub_torque_time_constant: 0.002
    tip_torque_time_constant: 0.002
    # sensor: white noise on every channel, three biased channels, two quantised ones
    noise_hub_angle: 1.0e-4                  # rad
    noise_hub_angle_rate: 1.0e-3             # rad/s
    noise_tip_deflection: 1.0e-4             # m
    noise_tip_deflection_rate: 1.0e-3        # m/s
    noise_tip_slope: 1.0e-4                  # 1
    noise_tip_slope_rate: 1.0e-2             # 1/s
    noise_tip_rotation: 1.0e-4               # rad
    noise_tip_rotation_rate: 1.0e-3          # rad/s
    noise_tip_rotation_slope: 1.0e-4         # rad/m
    noise_tip_rotation_slope_rate: 1.0e-2    # rad/(m s)
    bias_hub_angle: 2.0e-3                   # rad (an encoder's zero offset)
    bias_tip_deflection: 5.0e-4              # m
    bias_tip_rotation_rate: 2.0e-3           # rad/s (a gyro's offset)
    quantisation_hub_angle: 1.220703125e-4   # rad: 2^-13, a 15.6-bit encoder turn
    quantisation_tip_deflection: 6.103515625e-5   # m: 2^-14
    noise_seed: 1
