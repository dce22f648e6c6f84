# The paper's PinBall pipeline (section 4): `make demo`, or `cst-torchrl pinball [key=value ...]`.
layout: pinball_hard_multi
seed: 0
out: outputs/pinball

demos:
  path: null        # a saved DemonstrationSet directory (envs.pinball.io); null: the automatic demonstrator
  per_start: 1      # demonstrations per start state (the paper: one pair, one per start)

segment:
  preset: pinball        # configs/models/pinball.yaml: the models, detector settings and prior (k = 100,
                         #   M = 30, N = 50, s2 = 1e8, u = 100); the null keys below take the preset's values
  expected_length: null  # k
  num_kept: null         # M
  max_particles: null    # N
  gamma: null
  weight_var: null       # evidence prior
  u: null
  v: null
  merge_order: 3         # the learner's basis, used for merging
  alignment_variance: 0.25   # 0.5^2 isotropic Gaussians at the first demonstration's changepoints; 0: none
  overlap: 0.05              # merge overlap test: closest states within this distance in [0,1]^4

train:                # the default is a short run (minutes); the paper's experiment:
  runs: 4             #   train.runs=10 train.episodes=20 train.max_actions=10000 (about 30 min here)
  episodes: 4         # independent agents (seeds) per method, run as one batch; episodes each
  max_actions: 10000  # episode cap (the paper's; with a shorter cap few episodes of either agent end)
  flat_baseline: true
  resume: false       # continue from the checkpoints in `out`
  cst:                # the CST agent (deviations from the paper are marked; README "Deviations")
    option_init: lstsq+imitation  # '+'-joined steps of lstsq, imitation, replay (the paper: replay), or none
    imitation_margin: 10000.0     # deviation: Q_o += margin * P(demonstrated action | s), a ridge fit
    imitation_scope: children     #   over the option's segments (own), plus its children's (children),
                                  #   or its whole subtree's (subtree)
    update_inside_only: true      # deviation: an option learns only from steps inside its initiation set
    terminate_outside: false      # end an execution that leaves the option's initiation set (a failure)
    manager_replay: 100           # deviation: passes of replay of the demonstrations' option chains into
                                  #   the manager (0: none, the paper)
    initiation_negatives: 1.0     # uniform pseudo-negatives per positive in the initiation sets' first fit
    demo_negatives: false         # the other nodes' demonstrated states as negatives of that fit
    initiation_sweeps: 1000       # sweep cap of one fit call (the first fit's bulk of points)
