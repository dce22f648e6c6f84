# Gymnasium MountainCar-v0 preset (cst_torchrl.presets): one abstraction, the full state (position,
# velocity), order-1 Fourier. Nothing else: the detector's settings are the library's (k = 100,
# M = 30, N = 50, the particle filter) and the evidence prior is fitted to the demonstrations
# (EvidencePrior.fit; the hand-set u = 1000 of before is not needed: benchmarks/RESULTS.md,
# "MountainCar-v0 with library defaults"). Three skills a demonstration on seed 0.
models:
  - name: full
    columns: [0, 1]
    low: [-1.2, -0.07]
    high: [0.6, 0.07]
