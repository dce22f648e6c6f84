# The paper's PinBall pipeline (section 4): `make demo`, or `cst-torchrl pinball [key=value ...]`.
# Every key is typed by cst_torchrl.experiments.config.PinballConfig (an unknown key or a wrong type
# is refused); the CST agent's settings (train.cst.manager, train.cst.options) default to the
# library's measured winners (cst_torchrl.agents.CSTConfig; README "Deviations"), e.g.
#   train.cst.manager.replay=0 train.cst.options.alpha=0.0005 train.cst.options.epsilon=0.01
#   train.cst.options.update_inside_only=false train.cst.options.large_margin=0
#   train.cst.options.initiation.negative_ratio=1.0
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

# The paper's Figure 4 (cst_torchrl.experiments.figure4): `cst-torchrl pinball figure4=true` runs
# every agent of fig4.agents for train.runs runs x train.episodes episodes over the same seeds, the
# runs spread over fig4.pairs demonstration pairs (seeds seed..seed+pairs-1). The default is a short
# run; the paper's experiment (20 runs per agent, 50 episodes, 250 pre-learning episodes; measured
# 28 min on 2 cores, 11 min with the pre-learning cache warm: benchmarks/RESULTS.md, "Figure 4"):
#   cst-torchrl pinball figure4=true train.runs=20 train.episodes=50 fig4.prelearn_episodes=250
figure4: false
fig4:
  pairs: 5
  agents: [cst, skill_chaining, prelearned, replay_skill_chaining, flat]
  prelearn_episodes: 10       # skill-chaining episodes of each pre-learned run (the paper's 250), cached:
  cache_dir: outputs/prelearned   #   by config hash, reused by reruns
  replay_passes: 10           # replay + skill chaining: passes over its pair's demonstrations
  skill_chaining:
    termination_reward: 10000.0   # PinBall's goal reward, on reaching an option's target (the library's: 0)

# Where independent runs execute (figure4's shards): local (spawned processes) or ray (the [ray]
# extra: pip install -e '.[ray]'; a local instance of `workers` CPUs, or the cluster at ray_address)
engine: local
workers: 2
ray_address: null
