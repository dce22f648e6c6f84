# Gymnasium MountainCar-v0: one abstraction, the full state (position, velocity); order-1 Fourier.
models:
  - name: full
    columns: [0, 1]
    low: [-1.2, -0.07]
    high: [0.6, 0.07]
    basis: fourier
    order: 1
