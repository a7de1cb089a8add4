# Sensor noise against tip vibration: the paper's scenario with Gaussian noise of growing σ on
# the measured tip deflection rate ω̇(l) (it enters u through ζ1 = ẏ(l) + ω'(l) − φ(l) and
# k1 = 50; its late RMS in the paper's run is 9e-3 m/s), one seed (timo_sim_node.core.realism).
#   timo sweep src/timo_offline/config/sensor_noise.sweep.yaml --out sweeps/sensor_noise
# Any realism key sweeps the same way (noise_<quantity>, bias_<quantity>, quantisation_<quantity>,
# sensor_delay, <input>_limit, <input>_time_constant, events).  Noise on ω(l) itself would
# change nothing: the laws (11)-(13) never read ω(l).
base:
  scenario: paper
  set: [timo_plant.noise_seed=1]
grid:
  timo_plant.noise_tip_deflection_rate: [0.0, 0.003, 0.01, 0.03, 0.1, 0.3]
stability: false
