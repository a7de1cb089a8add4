# The paper's gains with k3 (hub angle, eq. 12) and k5 (tip rotation, eq. 13) on a grid.
#   timo sweep src/timo_offline/config/gains_k3_k5.sweep.yaml --out sweeps/k3_k5
# The grid holds the paper's k3 = 200, k5 = 1 (conditions (44), (45), (53) fail, yet the loop
# converges) and k3 = 800, k5 = 10, the nearest gains for which every condition (44)-(53) holds
# (timo_controller_node.core.stability.conforming_gains): 16 runs of the full 19 s.
base:
  scenario: paper
grid:
  timo_controller.k3: [100.0, 200.0, 400.0, 800.0]
  timo_controller.k5: [0.5, 1.0, 5.0, 10.0]
stability: true
