# CST on Gymnasium's MountainCar-v0 (`cst-torchrl train mountaincar [key=value ...]`): 4 energy-
# pumping demonstrations, one full-state abstraction, CST against flat Sarsa over 10 runs x 20
# episodes (the env's own 200-step limit). Typed by cst_torchrl.experiments.config.TrainCommandConfig.
defaults:
  - train_schema
  - _self_

env:
  id: MountainCar-v0           # through torchrl.envs.GymEnv (one-hot actions)
demos:
  demonstrator: envs.mountain_car:demonstrate
  kwargs: {n: 4, seed: 0}
seed: 0
out: outputs/mountaincar

segment:
  preset: mountaincar          # configs/models/mountaincar.yaml: the model, k, M, N and the prior (u = 1000)
  merge_order: 9               # = the options' Fourier order (the least-squares init needs it)
  alignment_variance: 0.0625   # 0.25^2 in the normalised state space
  overlap: 0.1

train:
  runs: 10
  episodes: 20
  max_actions: 200
  flat_baseline: true
  cst:
    manager:
      replay: 1000             # the demonstrated option chains, replayed to convergence
      initial_value: -200.0    # every return here is negative: untried choices start at a failed episode's
    options:
      order: 9                 # energy pumping switches at velocity 0: a sharper imitation (benchmarks/RESULTS.md)
      termination_reward: 10000.0   # the measured values (the library's default, the demonstrations' reward
      large_margin: 10000.0         #   scale, is 1 here: -1 a step)
      init:
        - _target_: cst_torchrl.skills.option_init.LeastSquares
        - _target_: cst_torchrl.skills.option_init.Imitation
          ridge: 1.0e-4        # the logistic imitation's penalty (the library's; benchmarks/RESULTS.md)
          margin: 10000.0
