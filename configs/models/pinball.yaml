# PinBall preset (cst_torchrl.presets): the full state (x, y, xdot, ydot), order-1 Fourier = 16
# features, with the paper's detector settings and the prior PinBall's returns need.
detector:
  expected_length: 100   # k
  num_kept: 30           # M (the paper prints M and N swapped)
  max_particles: 50      # N
  gamma: 1.0
  exact_below: 1000      # the exact MAP (DP) below 1,000 steps: demonstrations; the paper's M, N miss it (benchmarks/bench_map.py)
# The paper's delta read as a ridge would be s2 = 1e4; the goal's reward of 1e4 sits in the constant
# feature's weight, which that narrower prior pushes into a one-step segment of its own (docs/deviations.md).
prior: {weight_var: 1.0e8, u: 100.0, v: 1.0}
models:
  - name: full
    columns: [0, 1, 2, 3]
    low: [0, 0, -1, -1]
    high: [1, 1, 1, 1]
    basis: fourier
    order: 1
