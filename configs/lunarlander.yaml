# CST on Gymnasium's LunarLander-v3 (`cst-torchrl train lunarlander [key=value ...]`; needs the
# [box2d] extra): 10 landings of gymnasium's own heuristic controller, one full-state abstraction,
# CST against flat Sarsa over 10 runs x 50 episodes (the env's own 1,000-step limit). Typed by
# cst_torchrl.experiments.config.TrainCommandConfig; every setting not named here is the library's.
defaults:
  - train_schema
  - _self_

env:
  factory: envs.lunar_lander:make_env   # GymEnv(LunarLander-v3) + the landing signal `success`
demos:
  demonstrator: envs.lunar_lander:demonstrate   # heuristic landings from reset(seed), seed + 1, ...
  kwargs: {n: 10, seed: 0}
seed: 0
out: outputs/lunarlander

segment:
  preset: lunarlander          # configs/models/lunarlander.yaml: the 8-D state's bounds

train:
  runs: 10
  episodes: 50
  success_key: success         # a landing, not `terminated`: a crash terminates too
