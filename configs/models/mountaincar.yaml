# Gymnasium MountainCar-v0 preset (cst_torchrl.presets): one abstraction, the full state (position,
# velocity), order-1 Fourier; k = 100, M = 30, N = 50 (the particle filter: exact_below unset, as
# the MountainCar result was measured) and a broad noise prior, u = 1000: two segments a demonstration.
detector:
  expected_length: 100
  num_kept: 30
  max_particles: 50
  gamma: 1.0
prior: {weight_var: 1.0e4, u: 1000.0, v: 1.0}
models:
  - name: full
    columns: [0, 1]
    low: [-1.2, -0.07]
    high: [0.6, 0.07]
    basis: fourier
    order: 1
