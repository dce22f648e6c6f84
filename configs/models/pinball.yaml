# PinBall: one abstraction, the full state (x, y, xdot, ydot); order-1 Fourier = 16 features.
models:
  - name: full
    columns: [0, 1, 2, 3]
    low: [0, 0, -1, -1]
    high: [1, 1, 1, 1]
    basis: fourier
    order: 1
