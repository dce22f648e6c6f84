# uBot door-and-panel (the paper's section 5, appendix B): `cst-torchrl ubot [key=value ...]`
# (cst_torchrl.experiments.ubot): segment, flag, merge, regress and replay. Lengths in metres,
# angles in radians, times in control steps of 0.1 s. Every key is typed by
# cst_torchrl.experiments.config.UBotConfig (an unknown key or a wrong type is refused).
defaults:
  - ubot_schema
  - _self_

seed: 0
out: outputs/ubot   # JSON and figures; null: write nothing
threads: 1          # torch intra-op threads (the tensors are small; more threads than free cores slow it down)

demos:
  n: 12            # demonstrations generated (paper: 12) ...
  degraded: 3      # ... of which this many have noisy / dropped-out perception (paper: 3 discarded)

target:            # the segmentation's data (cst_torchrl.experiments.ubot.data)
  drop_idle: true  # idle steps (all-zero action: the operator's reaction delay) are not regression
                   # points; their time is added to the next moving step's reward

detector:          # appendix B: k = 50, M = 60, N = 120, order-1 Fourier over each abstraction
  preset: ubot     # configs/models/ubot.yaml: the six abstractions, those settings, the exact MAP
                   # below 1,000 steps (the demonstrations) and the segmentation prior s2 = 1e4, u = 100

quality:           # cst_torchrl.skills.quality.assess_chains
  z_threshold: 3.5         # flag a chain whose per-step log-prob is this many robust SDs below the median
  min_scale: 0.05          # nats per step: floor of the robust scale
  expected_segments: null  # optional extra tests, off
  min_segment_length: null

merge:             # cst_torchrl.skills.tree.SkillTree.from_chains
  order: 5         # the uBot's learner basis (appendix B: order-5 Fourier for the policies)
  overlap: 0.05         # the overlap test: a share overlap_share of each segment's states within
  overlap_share: 0.1    # overlap (in the abstraction's [0, 1]^d) of the other's
  # The segmentation's prior: the merge test's first-difference statistics (docs/deviations.md,
  # "merge test in first differences") merge the same skill at it (benchmarks/bench_ubot.py).
  prior: {weight_var: 10000.0, u: 100.0, v: 1.0}

policy:            # appendix B: ridge over an order-5 Fourier basis, lambda by 10-fold CV
  order: 5
  folds: 10
  drop_idle: true  # leave out rows with a zero motor action (the operator's reaction delay)

replay:
  trials: 10               # perturbed starts per test (paper: 9 of 10 successes)
  success: 9               # successes out of `trials` that count as "replays"
  max_demos: 9             # largest n tried for "demonstrations needed"
  time_factor: 2.0         # a skill fails if it runs longer than this times its longest demo segment
  start_pose: [0.7, 0.0, 0.0]
  perturbation: [0.2, 0.25, 0.15]   # uniform +- (x m, y m, heading rad) around start_pose
  extra_perturbations:     # further runs of the same tests with wider start ranges
    - [0.4, 0.5, 0.3]
  noise_scale: 1.0         # sensor noise of the replay robots
  seed: 1

# Hard-coded stopping conditions (the next skill's initiation set, as the demonstrator switches;
# distances are the far ends of the demonstrator's per-demonstration stop ranges).
stop:
  a_door_distance: 0.58    # a: door marker in view and the torso within this distance of it
  c_orange_distance: 1.48  # c: orange marker in view and the torso within this distance of it
  e_panel_distance: 0.86   # e: panel marker in view and the torso within this distance of it
  # b: the door is wide open and the orange marker is in view; d: the panel marker comes into
  # view; f: the panel registers the press (the episode terminates).
