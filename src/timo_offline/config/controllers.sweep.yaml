# The paper's controller beside two baselines on plants with a lighter and a heavier tip mass.
#   timo sweep src/timo_offline/config/controllers.sweep.yaml --out sweeps/controllers
# timo_controller.controller is a grid key like any other (a short name, package.module:Class
# or path/to/file.py:Class); a plug-in's own parameter can be swept when every controller of
# the sweep declares it (timo_controller.kp over [pd, pd_boundary], say).  The paper's
# stability conditions are computed for the paper's rows only.
base:
  scenario: paper
grid:
  timo_controller.controller: [paper, pd_boundary, lqg]
  timo_plant.tip_mass: [1.0, 2.0, 3.0]
stability: true
