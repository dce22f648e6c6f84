"""OptionManager: masking, the SMDP update, and the TorchRL face (primer, rollouts, partial resets)."""

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import Observed
from cst_torchrl.manager import OptionManager, OptionState, SarsaConfig
from cst_torchrl.skills.option import OptionLearning, OptionSet

X = Abstraction("x", (0,), (0.0,), (1.0,))
FULL = Abstraction("full", (0, 1, 2, 3), (0.0, 0.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0))


def half_sets(runs=1):
    """Option 0 (root): x >= 0.5; option 1 (targets option 0): x <= 0.5 (see test_option)."""
    opts = OptionSet(runs, [X], [0, 0], [-1, 0], [5, 7], OptionLearning(), num_actions=3)
    init = opts.groups[0].initiation
    init.weight[:, 0] = torch.tensor([0.0, 4.0, 0.0])
    init.weight[:, 1] = torch.tensor([0.0, -4.0, 0.0])
    return opts


def test_the_manager_never_picks_an_option_outside_its_initiation_set():
    opts = half_sets()
    man = OptionManager(opts, X, 1, SarsaConfig(order=2, epsilon=1.0), actions=3, generator=torch.Generator().manual_seed(0))
    x = torch.rand(4000, 1, generator=torch.Generator().manual_seed(1))
    run = torch.zeros(4000, dtype=torch.long)
    c = man.choose(Observed(x, run))
    inside = opts.contains(x, run)
    o = c - 3
    assert (inside[o >= 0].gather(1, o[o >= 0].unsqueeze(1))).all()
    # greedy with the options valued far above the primitives: the available option always wins
    man.q.weight[0, 0, 3:, 0] = 1000.0
    c = man.choose(Observed(x, run), epsilon=0.0)
    want = torch.where(x[:, 0] >= 0.5, 3, 4)  # option 0 above 0.5, option 1 below (its target not reached)
    assert torch.equal(c, want)
    # uniform exploration reaches both options where they are available
    man.q.weight.zero_()
    c = man.choose(Observed(x, run))
    assert ((c == 3) & (x[:, 0] >= 0.5)).sum() > 400 and ((c == 4) & (x[:, 0] < 0.5)).sum() > 400  # 1 in 4 of ~2000 each
    assert not ((c == 3) & (x[:, 0] < 0.5)).any() and not ((c == 4) & (x[:, 0] > 0.5)).any()


def test_smdp_update_over_a_k_step_option_equals_the_closed_form():
    torch.manual_seed(0)
    man = OptionManager(half_sets(2), X, 2, SarsaConfig(order=3, alpha=0.01, gamma=0.9), actions=3)
    man.q.weight.normal_()
    W0 = man.q.weight.clone()
    s, s2 = torch.tensor([[0.3], [0.8]]), torch.tensor([[0.45], [0.2]])
    choice, nxt = torch.tensor([4, 1]), torch.tensor([0, 3])
    G, k, run = torch.tensor([-7.5, 3.0]), torch.tensor([3, 1]), torch.tensor([0, 1])
    terminal = torch.tensor([False, True])
    man.smdp_update(s, choice, G, k, s2, nxt, terminal, run)
    phi, phi2 = man.features(s), man.features(s2)
    for b in range(2):
        q = W0[run[b], 0, choice[b]] @ phi[b]
        q2 = W0[run[b], 0, nxt[b]] @ phi2[b]
        target = G[b] + (0.0 if terminal[b] else 0.9 ** int(k[b]) * q2)
        expect = W0[run[b], 0, choice[b]] + 0.01 * (target - q) * man.q.step_scales * phi[b]
        assert torch.allclose(man.q.weight[run[b], 0, choice[b]], expect, atol=1e-5)
    changed = (man.q.weight != W0).any(-1)
    assert changed.sum() == 2  # only the two updated rows


def pinball_manager(R=2, E=2):
    """Options whose sets hold everywhere (unfitted), valued high: every env runs option 0."""
    opts = OptionSet(R, [FULL], [0, 0], [-1, 0], [1000, 1000], OptionLearning(), num_actions=5)
    man = OptionManager(opts, FULL, R, SarsaConfig(epsilon=0.0), actions=5, envs_per_run=E,
                        generator=torch.Generator().manual_seed(0))
    man.q.weight[:, 0, 5, 0] = 100.0  # option 0 (choice 5); option 1's target (option 0's set) always holds
    return man


def test_rollout_with_the_primer_keeps_per_env_option_state():
    from envs.pinball import PinBallEnv

    man = pinball_manager()
    env = TransformedEnv(PinBallEnv(batch_size=(4,), seed=0), man.make_tensordict_primer())
    td = env.rollout(12, policy=man, break_when_any_done=False)
    assert td.batch_size == (4, 12)
    assert (td["cst", "option"] == 0).all() and (td["cst", "choice"] == 5).all()
    assert torch.equal(td["cst", "option_steps"], torch.arange(1, 13).expand(4, 12))  # carried across steps
    assert td["cst", "decision"][:, 0].all() and not td["cst", "decision"][:, 1:].any()
    # the start state is kept for the whole execution
    assert torch.equal(td["cst", "choice_start"], td["observation"][:, :1].expand(-1, 12, -1))


def test_partial_reset_clears_the_option_of_the_finished_env_only():
    from envs.pinball import PinBallEnv

    man = pinball_manager()
    base = PinBallEnv(batch_size=(4,), seed=0)
    env = TransformedEnv(base, man.make_tensordict_primer())
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.step(man(td)))
    assert td["cst", "option_steps"].tolist() == [3, 3, 3, 3] and (td["cst", "option"] == 0).all()
    td["_reset"] = torch.tensor([[False], [True], [False], [False]])
    td = env.reset(td)
    assert td["cst", "option"].tolist() == [0, -1, 0, 0] and td["cst", "option_steps"].tolist() == [3, 0, 3, 3]
    assert td["cst", "choice"].tolist() == [5, -1, 5, 5]
    td = man(td)
    assert td["cst", "option_steps"].tolist() == [4, 1, 4, 4] and td["cst", "decision"].tolist() == [False, True, False, False]
    # an env that reaches the goal in a rollout is reset alone: its option restarts, the others run on
    tx, ty = base.layout.target
    start = torch.tensor([[tx, ty, 0.0, 0.0], [0.2, 0.9, 0.0, 0.0], [0.2, 0.9, 0.0, 0.0], [0.2, 0.9, 0.0, 0.0]],
                         dtype=torch.float64)
    td0 = env.reset()
    td0["state"], td0["observation"] = start, start.float()  # the env steps from "state"
    out = env.rollout(6, policy=man, tensordict=td0, auto_reset=False, break_when_any_done=False)
    assert out["next", "terminated"][0, 0].item() and not out["next", "terminated"][1:, 0].any()
    assert out["cst", "option_steps"][0].tolist() == [1, 1, 2, 3, 4, 5]
    assert out["cst", "option_steps"][1:].tolist() == [[1, 2, 3, 4, 5, 6]] * 3


def test_option_state_empty_defaults():
    s = OptionState.empty(3, 4)
    assert s.option.tolist() == [-1] * 3 and s.choice.tolist() == [-1] * 3 and s.start.shape == (3, 4)
