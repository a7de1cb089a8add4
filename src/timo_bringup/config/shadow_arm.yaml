# An arm for the shadow twin (README "Shadow twin and fault detection"): the paper's plant and
# controller with what hardware adds (timo_sim_node.core.realism): Gaussian noise on every
# measured channel (about 1-2 % of each channel's RMS in the paper's closed loop), an 18-bit
# hub encoder (2π/2^18 rad), a bias on the tip slope, and a first-order lag of 2 ms on every
# actuator, which therefore publishes applied_command.  Every key not given here keeps the
# paper's value, so the file works alone:
#   timo twin --scenario shadow_arm.yaml --namespace /arm --record bags/arm
#   timo shadow bags/arm --scenario shadow_arm.yaml --out bags/arm_shadow
#   plant_node --ros-args -r __ns:=/shadow --params-file shadow_arm.yaml -p mode:=shadow \
#     -r real/boundary_state:=/arm/boundary_state -r real/applied_command:=/arm/applied_command \
#     -r real/command:=/arm/command
# As the shadow's model it is the arm's own parameters (calibrated.yaml of timo calibrate
# replaces it); its sensor keys say what the shadow expects of the sensor: the bias is
# subtracted, the noise and the quantisation set the band of each channel unless a
# calibration.json gives them (shadow_calibration).
/**/timo_plant:
  ros__parameters:
    noise_hub_angle: 2.0e-5                 # rad
    noise_hub_angle_rate: 2.0e-4            # rad/s
    noise_tip_deflection: 2.0e-5            # m
    noise_tip_deflection_rate: 2.0e-4       # m/s
    noise_tip_slope: 1.0e-4                 # 1
    noise_tip_slope_rate: 5.0e-3            # 1/s
    noise_tip_rotation: 2.0e-5              # rad
    noise_tip_rotation_rate: 5.0e-4         # rad/s
    noise_tip_rotation_slope: 2.0e-4        # rad/m
    noise_tip_rotation_slope_rate: 5.0e-3   # rad/(m s)
    quantisation_hub_angle: 2.396844980841822e-5   # 2π/2^18 rad: an 18-bit encoder
    bias_tip_slope: 1.0e-4                  # 1
    tip_force_time_constant: 0.002          # s
    hub_torque_time_constant: 0.002         # s
    tip_torque_time_constant: 0.002         # s
    noise_seed: 1
