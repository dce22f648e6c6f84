# Gymnasium LunarLander-v3 preset (cst_torchrl.presets): one abstraction, the full 8-D state,
# order-1 Fourier (2^8 = 256 features); the library's detector settings and its fitted data-set
# prior. The bounds are the range the heuristic demonstrator visits from the starts of seeds 0-199
# (envs/lunar_lander.py), rounded out: gymnasium's own observation space (+-2.5 for the position,
# +-10 for the speeds, +-2 pi for the angle) would squeeze every state into a few percent of
# [0, 1]. Values beyond the bounds are clipped.
models:
  - name: full
    columns: [0, 1, 2, 3, 4, 5, 6, 7]
    #      x     y     vx    vy    angle  spin  leg1  leg2
    low:  [-1.0, -0.3, -1.5, -1.5, -1.6, -1.7, 0.0, 0.0]
    high: [1.0,  1.6,  1.5,  0.6,  1.6,  1.7,  1.0, 1.0]
    basis: fourier
    order: 1
