# The paper's scenario with the actuator bounds the paper lists beside its gains (section 4:
# "u_m = 20, γ1m = γ2m = 1"; SPEC.md reads them as unused there, and the paper's own run has
# γ1 peaking at 28 N m).  Here they saturate the plant's inputs: |u| <= 20 N, |γ1| <= 1 N m,
# |γ2| <= 1 N m (timo_sim_node.core.realism).  Every key not given here keeps the paper's value
# (the plant's and the controller's defaults are paper_scenario.yaml's), so the file works alone:
#   timo sim --scenario paper_saturated.yaml --out saturated.npz
#   timo twin --scenario paper_saturated.yaml --record bags/saturated
#   ros2 launch timo_bringup twin.launch.py scenario:=<share>/config/paper_saturated.yaml
# The controller does not know the bounds (it computes the paper's laws); the plant reports the
# applied input on applied_command and counts saturated periods in its diagnostics.
/**/timo_plant:
  ros__parameters:
    tip_force_limit: 20.0       # u_m, N
    hub_torque_limit: 1.0       # γ1m, N m
    tip_torque_limit: 1.0       # γ2m, N m
