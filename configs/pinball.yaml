# The paper's PinBall pipeline (section 4): `make demo`, or `cst-torchrl pinball [key=value ...]`.
# Every key is typed by cst_torchrl.experiments.config.PinballConfig (an unknown key or a wrong type
# is refused); the CST agent's settings (train.cst.manager, train.cst.options) default to the
# library's measured winners (cst_torchrl.agents.CSTConfig; README "Deviations"), e.g.
#   train.cst.manager.replay=0 train.cst.options.update_inside_only=false train.cst.options.large_margin=0
#   'train.cst.options.init=[{_target_: cst_torchrl.skills.option_init.Replay}]'   (the paper's)
defaults:
  - pinball_schema
  - _self_

layout: pinball_hard_multi
seed: 0
out: outputs/pinball

demos:
  path: null        # a saved DemonstrationSet directory (envs.pinball.io); null: the automatic demonstrator
  per_start: 1      # demonstrations per start state (the paper: one pair, one per start)

segment:
  preset: pinball        # configs/models/pinball.yaml: the models, detector settings and prior (k = 100,
                         #   M = 30, N = 50, exact MAP below 1,000 steps, s2 = 1e8, u = 100); set
                         #   segment.expected_length, num_kept, max_particles, gamma, weight_var, u, v to override
  merge_order: 3         # the learner's basis, used for merging
  alignment_variance: 0.25   # 0.5^2 isotropic Gaussians at the first demonstration's changepoints; 0: none
  overlap: 0.05              # merge overlap test: a share overlap_share of each segment's states within
  overlap_share: 0.1         #   this distance (in [0,1]^4) of the other's; 0: any pair of states (touching)

train:                # the default is a short run (minutes); the paper's experiment:
  runs: 4             #   train.runs=10 train.episodes=20
  episodes: 4         # independent agents (seeds) per method, run as one batch; episodes each
  max_actions: 10000  # episode cap (the paper's; with a shorter cap few episodes of either agent end)
  flat_baseline: true
  resume: false       # continue from the checkpoints in `out`
