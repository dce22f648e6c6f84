# CST on Gymnasium's MountainCar-v0 (`cst-torchrl train mountaincar [key=value ...]`): 4 energy-
# pumping demonstrations, one full-state abstraction, CST against flat Sarsa over 10 runs x 20
# episodes (the env's own 200-step limit). Typed by cst_torchrl.experiments.config.TrainCommandConfig.
# Every CST and segmentation setting is the library's (issue 24, "defaults that hold"): the
# manager's untried choices start at twice the demonstrations' lowest return (docs/deviations.md,
# 41), which is what the hand-set initial_value -200 did; the old example's replay 1,000, option
# and merge order 9, 10,000s, alignment variance and prior u = 1000 were measured not needed
# (benchmarks/RESULTS.md, "MountainCar-v0 with library defaults").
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
  preset: mountaincar          # configs/models/mountaincar.yaml: the state's bounds, nothing else

train:
  runs: 10
  episodes: 20
  max_actions: 200
  flat_baseline: true
