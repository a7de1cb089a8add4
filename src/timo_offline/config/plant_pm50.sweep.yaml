# Monte Carlo: the paper's gains on plants whose seven physical parameters are each drawn
# uniformly within ±50 % of the paper's values (robustness to parameter uncertainty).
#   timo sweep src/timo_offline/config/plant_pm50.sweep.yaml --out sweeps/plant_pm50
# The link length l stays 1 m: the controller uses it as known geometry (link_length in
# ẏ(l) = ω̇(l) + l θ̇), so it is not an uncertain parameter of the paper's laws.
base:
  scenario: paper
random:
  timo_plant.mass_per_length: {relative: 0.5}
  timo_plant.tip_mass: {relative: 0.5}
  timo_plant.bending_stiffness: {relative: 0.5}
  timo_plant.rotary_inertia: {relative: 0.5}
  timo_plant.tip_inertia: {relative: 0.5}
  timo_plant.hub_inertia: {relative: 0.5}
  timo_plant.shear_stiffness: {relative: 0.5}
samples: 200
seed: 1
stability: true
