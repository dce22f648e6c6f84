# uBot preset (cst_torchrl.presets): the six sensorimotor abstractions (envs.ubot.ABSTRACTIONS),
# order-1 Fourier each, with the paper's detector settings (appendix B: k = 50, M = 60, N = 120).
detector:
  expected_length: 50
  num_kept: 60
  max_particles: 120
  gamma: 1.0
  exact_below: 1000      # the exact MAP (DP) below 1,000 steps: demonstrations; the paper's M, N miss it (benchmarks/bench_map.py)
prior: {weight_var: 10000.0, u: 100.0, v: 1.0}
models:
- name: torso-purple
  columns:
  - 0
  - 1
  low:
  - -1.0
  - -0.6981317007977318
  high:
  - 5.0
  - 0.6981317007977318
  basis: fourier
  order: 1
  motor: 0
- name: torso-orange
  columns:
  - 2
  - 3
  low:
  - -1.0
  - -0.6981317007977318
  high:
  - 5.0
  - 0.6981317007977318
  basis: fourier
  order: 1
  motor: 0
- name: torso-yellow
  columns:
  - 4
  - 5
  low:
  - -1.0
  - -0.6981317007977318
  high:
  - 5.0
  - 0.6981317007977318
  basis: fourier
  order: 1
  motor: 0
- name: endpoint-purple
  columns:
  - 6
  - 7
  - 8
  low:
  - -0.5
  - -0.75
  - -0.75
  high:
  - 1.0
  - 0.75
  - 0.75
  basis: fourier
  order: 1
  motor: 1
- name: endpoint-orange
  columns:
  - 9
  - 10
  - 11
  low:
  - -0.5
  - -0.75
  - -0.75
  high:
  - 1.0
  - 0.75
  - 0.75
  basis: fourier
  order: 1
  motor: 1
- name: endpoint-yellow
  columns:
  - 12
  - 13
  - 14
  low:
  - -0.5
  - -0.75
  - -0.75
  high:
  - 1.0
  - 0.75
  - 0.75
  basis: fourier
  order: 1
  motor: 1
