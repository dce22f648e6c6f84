"""Skill chaining (Konidaris & Barto 2009): the growth rules on hand-made transitions, a chain grown
on a small PinBall layout (checked step by step against the rules), save/load mid-chain, the
manager's replay of demonstrations, and the pre-learned-skills cache."""

import pytest
import torch

from cst_torchrl.agents import (ManagerConfig, PrelearnedAgent, SkillChainingAgent, SkillChainingConfig, Trainer,
                                load_agent, prelearn, save_agent)
from cst_torchrl.agents.skill_chaining import demonstrated_transitions
from cst_torchrl.basis import Abstraction
from cst_torchrl.learners import Observed
from cst_torchrl.sealed import read_checkpoint
from cst_torchrl.skills.growing import GrowingOptionSet
from cst_torchrl.skills.option import OptionLearning, Transition

FULL = Abstraction("full", (0, 1, 2, 3), (0.0, 0.0, -1.0, -1.0), (1.0, 1.0, 1.0, 1.0))


def state(x, y=0.5):
    return torch.tensor([[x, y, 0.0, 0.0]])


def options(runs=2, capacity=3, termination_reward=10000.0, backend="auto", **kw):
    """Skill chaining's options of ``runs`` runs seeing one env row (``rows=1``) unless told."""
    kw = {"gestation": 2, "max_children": 2, "num_actions": 5, "rows": 1, "step_cap": 250,
          "generator": torch.Generator().manual_seed(0)} | kw
    cfg = OptionLearning(termination_reward=termination_reward, update_inside_only=False)
    return GrowingOptionSet(runs, FULL, 4, cfg, capacity=capacity, backend=backend, **kw)


def set_region(opts, run, option, x0):
    """Give ``option`` of ``run`` the initiation set ``x >= x0`` (logit ``2 x - 2 x0`` over the
    classifier's features ``1`` and ``2 x - 1``) and end its gestation."""
    ic = opts.groups[0].initiation
    coef = ic.basis.coefficients
    w = torch.zeros(ic.num_features)
    w[(coef.sum(1) == 0).nonzero()] = 1.0 - 2.0 * x0
    w[((coef[:, 0] == 1) & (coef.sum(1) == 1)).nonzero()] = 1.0
    ic.weight[run, option] = w
    opts.gestating[run, option] = False


def grow(opts, s, s2, goal=False, run=0):
    return opts.grow(s, s2, torch.tensor([goal]), run=torch.tensor([run]))


def test_entering_the_goal_creates_a_root_option_in_that_run_only():
    o = options()
    assert not o.contains(torch.rand(6, 4), torch.tensor([0, 1] * 3)).any()  # no options yet
    assert grow(o, state(0.3), state(0.5), goal=True, run=1)
    assert o.active.tolist() == [[False] * 3, [True, False, False]]
    assert o.run_parent[1, 0] == -1 and o.gestating[1, 0] and torch.equal(o.trigger[1, 0], state(0.3)[0])
    assert not grow(o, state(0.3), state(0.5), goal=False, run=0)  # no event: nothing


def test_a_new_set_is_first_fit_on_the_last_step_cap_states_of_its_creation_trajectory():
    o = options(step_cap=3)
    path = [state(0.1 * k) for k in range(1, 7)]  # one episode: 0.1 -> 0.2 -> ... -> 0.6, the goal at 0.6
    for s, s2 in zip(path[:-2], path[1:-1]):
        assert not grow(o, s, s2)
    assert grow(o, path[-2], path[-1], goal=True)
    ic = o.groups[0].initiation
    x, y = ic.data(0, 0)
    window = ic.normalise(torch.cat(path[2:5]))  # the last step_cap = 3 states, up to the trigger 0.5
    assert torch.equal(x[y], window.to(x.dtype)) and (~y).sum() == 3  # and one pseudo-negative each
    assert o.contains(torch.cat(path[2:5]), torch.zeros(3, dtype=torch.long))[:, 0].all()
    # a reset (s is not the previous s'): the next trajectory starts afresh, here at its trigger
    o2 = options(step_cap=3)
    grow(o2, path[0], path[1])
    grow(o2, path[3], path[4], goal=True)
    x2, y2 = o2.groups[0].initiation.data(0, 0)
    assert torch.equal(x2[y2], ic.normalise(path[3]).to(x2.dtype))
    with pytest.raises(ValueError, match="transitions of 2 rows, built for 1"):
        o2.grow(path[0].repeat(2, 1), path[1].repeat(2, 1), torch.tensor([False, False]), run=torch.tensor([0, 1]))


def test_no_option_is_created_inside_a_gestating_set():
    o = options()
    grow(o, state(0.3), state(0.5), goal=True)
    assert o.gestating[0, 0] and o.contains(state(0.3), torch.tensor([0]))[0, 0]
    assert not grow(o, state(0.3), state(0.5), goal=True)  # from inside option 0's set
    assert o.active[0].sum() == 1


def test_a_mature_set_is_a_target_event_and_options_chain_back_from_the_goal():
    o = options(capacity=4)
    grow(o, state(0.8), state(0.9), goal=True)
    set_region(o, 0, 0, 0.6)
    assert not grow(o, state(0.7), state(0.65))  # inside option 0's set: no event, and not from outside
    assert not grow(o, state(0.7), state(0.9), goal=True)  # the goal entered from inside I_0
    assert grow(o, state(0.5), state(0.62))  # I_0 entered from outside every set
    assert o.run_parent[0, :2].tolist() == [-1, 0] and o.gestating[0, 1]
    set_region(o, 0, 1, 0.4)
    assert not grow(o, state(0.5), state(0.62))  # from inside I_1 (x >= 0.4)
    assert grow(o, state(0.3), state(0.45))  # I_1 from outside: the chain's third option
    assert o.run_parent[0, :3].tolist() == [-1, 0, 1]
    # the targets, per run: option 1 ends where I_0 holds, option 2 where I_1 holds, option 0 at the goal
    hold = o.target_holds(state(0.5).repeat(2, 1), torch.tensor([0, 0]), goal=torch.tensor([False, True]))
    assert hold[0, :3].tolist() == [False, False, True] and hold[1, :3].tolist() == [True, False, True]


def test_branching_capacity_and_one_option_per_run_per_step():
    two = state(0.3).repeat(2, 1)
    o2 = options(runs=1, rows=2)
    assert o2.grow(two, two + 0.1, torch.tensor([True, True]), run=torch.tensor([0, 0]))
    assert o2.active[0].sum() == 1  # two rows of one run: one option
    o = options(runs=1, capacity=3, max_children=2)
    grow(o, state(0.3), state(0.4), goal=True)
    set_region(o, 0, 0, 0.9)
    grow(o, state(0.3), state(0.5), goal=True)  # a second root (the goal entered from outside I_0)
    set_region(o, 0, 1, 0.95)
    assert not grow(o, state(0.3), state(0.5), goal=True)  # the goal has its max_children = 2
    assert grow(o, state(0.3), state(0.92))  # I_0 still has room
    assert o.active[0].all()
    set_region(o, 0, 2, 0.99)
    assert not grow(o, state(0.2), state(0.97))  # every slot used


def test_gestation_counts_successes_then_freezes_the_set():
    o = options(runs=1, gestation=2)
    grow(o, state(0.3), state(0.5), goal=True)
    ic = o.groups[0].initiation
    first = int(ic.size[0, 0])  # the creation trajectory's states and their pseudo-negatives
    run, opt = torch.tensor([0]), torch.tensor([0])
    o.refine(state(0.2), torch.tensor([False]), run, opt)
    o.refine(state(0.7), torch.tensor([True]), run, opt)
    assert o.gestating[0, 0] and o.successes[0, 0] == 1 and ic.size[0, 0] == first + 2
    o.refine(state(0.8), torch.tensor([True]), run, opt)
    assert not o.gestating[0, 0] and o.successes[0, 0] == 2  # mature after `gestation` successes
    w, n = ic.weight.clone(), ic.size.clone()
    x = torch.rand(200, 4)
    before = o.contains(x, torch.zeros(200, dtype=torch.long))[:, 0]
    assert torch.equal(before, ic.contains(x, torch.zeros(200, dtype=torch.long))[:, 0])  # the classifier now
    o.refine(state(0.1), torch.tensor([False]), run, opt)
    assert torch.equal(ic.weight, w) and torch.equal(ic.size, n) and o.successes[0, 0] == 2  # fixed


def test_termination_reward_follows_each_runs_own_targets():
    o = options(runs=2, termination_reward=100.0)
    grow(o, state(0.3), state(0.5), goal=True, run=0)
    grow(o, state(0.3), state(0.5), goal=True, run=1)
    set_region(o, 1, 0, 0.6)
    grow(o, state(0.5), state(0.7), run=1)  # run 1: option 1 targets option 0; run 0 has no option 1
    s, a = state(0.4).repeat(2, 1), torch.tensor([2, 2])
    o.q_update(s, a, torch.tensor([-1.0, -1.0]), s, torch.tensor([True, True]), torch.tensor([0, 1]),
               torch.tensor([0, 1]))
    grp = o.groups[0]
    phi = grp.features(s[:1])[0]
    gain = o.groups[0].q.alpha * (grp.q.step_scales * phi * phi).sum()
    q = o.q_values(Observed(s, torch.tensor([0, 1])), torch.tensor([0, 1]))[:, 2]
    torch.testing.assert_close(q, torch.stack([-1.0 * gain, 99.0 * gain]).float())  # root: no bonus


def test_every_option_whose_set_holds_learns_off_policy_from_every_step():
    """Konidaris & Barto 2009: a step updates each option of the row's run whose initiation set holds
    at ``s``, executing or not, by Q-learning from zero weights (so ``delta = r``, plus the
    termination reward where a non-root's target holds at ``s'``); not those whose set does not
    hold, nor an inactive row's run."""
    o = options(runs=2, termination_reward=100.0)
    grow(o, state(0.05), state(0.5), goal=True, run=0)
    set_region(o, 0, 0, 0.2)  # run 0, option 0: the goal's option, x >= 0.2
    grow(o, state(0.1), state(0.3), run=0)
    set_region(o, 0, 1, 0.1)  # option 1 targets option 0, x >= 0.1
    grow(o, state(0.05), state(0.3), run=0)
    set_region(o, 0, 2, 0.8)  # option 2 targets option 0, x >= 0.8: not at s
    grow(o, state(0.05), state(0.5), goal=True, run=1)
    set_region(o, 1, 0, 0.2)
    assert o.active.sum(1).tolist() == [3, 1] and o.run_parent[0].tolist() == [-1, 0, 0]
    s, s2, run = state(0.4).repeat(2, 1), state(0.45).repeat(2, 1), torch.tensor([0, 1])
    no = torch.tensor([False, False])
    o.step(Transition(Observed(s, run), Observed(s2, run), torch.tensor([3, 3]), torch.tensor([-1.0, -1.0]).double(),
                      no, torch.tensor([-1, -1]), torch.zeros(2, dtype=torch.long), torch.tensor([True, False])))
    grp = o.groups[0]
    phi = grp.features(s[:1])[0]
    gain = grp.q.alpha * (grp.q.step_scales * phi * phi).sum()
    q = torch.stack([o.q_values(Observed(s, run), torch.full((2,), k))[:, 3] for k in range(3)], 1)  # [run, option]
    torch.testing.assert_close(q, torch.tensor([[-1.0 * gain, 99.0 * gain, 0.0], [0.0, 0.0, 0.0]]).float())
    assert (o.q_values(Observed(s, run), torch.zeros(2, dtype=torch.long))[:, :3] == 0).all()  # other actions untouched


# ---------------------------------------------------------------------- a chain grown on PinBall
def tiny_pinball(runs, seed=0):
    """An empty box with a large goal in the middle and four starts around it."""
    from envs.pinball import Layout, PinBallEnv, load_layout

    box = load_layout("pinball_empty")
    starts = ((0.15, 0.5), (0.85, 0.5), (0.5, 0.15), (0.5, 0.85))
    layout = Layout("tiny", box.ball_radius, (0.5, 0.5), 0.1, starts, box.polygons)
    return PinBallEnv(layout, batch_size=(runs,), seed=seed, dtype=torch.float64)


def tiny_agent(**kw):
    """Small bases, a short step cap and gestation, a pure chain (one option an event), and an
    exploring manager, so that a chain of three grows within seconds."""
    cfg = dict(manager=ManagerConfig(order=2, replay=0, epsilon=0.5), order=2, gestation=2, step_cap=60,
               max_options=6, max_children=1, termination_reward=10000.0) | kw
    return SkillChainingAgent(FULL, SkillChainingConfig(**cfg))


@pytest.fixture(scope="module")
def grown():
    """40 episodes (cap 200 steps) of 2 runs, every step checked against the rules; returns the
    trainer and the violations found."""
    tr = Trainer(tiny_agent(), tiny_pinball(2), episodes=40, runs=2, seed=0, max_episode_steps=200)
    o = tr.manager.options
    ic = o.groups[0].initiation
    bad, frozen = [], {}
    while not tr.finished:
        active = o.active.clone()
        tr.step()
        for r, k in (o.active & ~active).nonzero().tolist():
            if k != int(active[r].sum()):
                bad.append(f"run {r}: option {k} not created in order")
            p = int(o.run_parent[r, k])
            if p >= 0 and not bool(o.mature[r, p]):
                bad.append(f"run {r}: option {k} targets option {p} in gestation")
            s = o.trigger[r, k].unsqueeze(0)
            others = active[r].nonzero().squeeze(-1)
            if bool(ic.contains(s.expand(others.numel(), -1), torch.full_like(others, r), others).any()):
                bad.append(f"run {r}: option {k} created inside an existing initiation set")
        for r, k in o.mature.nonzero().tolist():
            now = (ic.weight[r, k].clone(), int(ic.size[r, k]), int(o.successes[r, k]))
            if (r, k) not in frozen:
                frozen[(r, k)] = now
                if now[2] != o.gestation:
                    bad.append(f"run {r}: option {k} matured after {now[2]} successes")
            elif not (torch.equal(now[0], frozen[(r, k)][0]) and now[1:] == frozen[(r, k)][1:]):
                bad.append(f"run {r}: mature option {k}'s initiation set changed")
    return tr, bad


def test_pinball_chain_grows_from_the_goal_backwards_by_the_rules(grown):
    tr, bad = grown
    o = tr.manager.options
    assert bad == []
    assert o.run_parent[:, 0].tolist() == [-1, -1] and o.active[:, 0].all()  # the goal's option first
    depth = [int(o.active[r].sum()) for r in range(2)]
    assert max(depth) >= 3  # a chain: goal <- 0 <- 1 <- 2
    for r in range(2):
        for k in range(1, depth[r]):
            assert int(o.run_parent[r, k]) == k - 1  # one option an event: each targets the one before
    assert tr.log.option_successes.sum() > 0


def test_save_load_round_trips_an_agent_mid_chain(grown, tmp_path):
    tr, _ = grown
    man, o = tr.manager, tr.manager.options
    assert o.gestating.any() and o.mature.any()  # mid-chain: a target event and an option in gestation
    agent, loaded = load_agent(save_agent(tmp_path / "sc.pt", tr.agent, man))
    assert isinstance(agent, SkillChainingAgent) and agent.config == tr.agent.config
    sd, sd2 = man.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and all(torch.equal(sd[k], sd2[k]) for k in sd)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(64, 4, generator=g) * torch.tensor([1.0, 1.0, 2.0, 2.0]) - torch.tensor([0.0, 0.0, 1.0, 1.0])
    run = torch.arange(64) % 2
    for m in (man, loaded):
        m.generator.manual_seed(11)
    assert torch.equal(man.choose(Observed(x, run)), loaded.choose(Observed(x, run)))
    assert torch.equal(man.mask(Observed(x, run)), loaded.mask(Observed(x, run)))
    opt = torch.arange(64) % int(o.active.sum(1).min())
    assert torch.equal(o.q_values(Observed(x, run), opt), loaded.options.q_values(Observed(x, run), opt))
    assert torch.equal(o.terminates(Observed(x, run), opt, torch.zeros_like(opt))[0],
                       loaded.options.terminates(Observed(x, run), opt, torch.zeros_like(opt))[0])


# ---------------------------------------------------------------------- replay + skill chaining
def test_demonstrations_replay_into_the_manager_last_step_first():
    x = torch.tensor([[0.2, 0.5, 0.0, 0.0], [0.3, 0.5, 0.1, 0.0]])
    demo = {"observation": x, "action": torch.tensor([0, 4]), "reward": torch.tensor([-5.0, 10000.0])}
    _, a, r, k, s2, a2, term = demonstrated_transitions([demo])
    assert a.tolist() == [4, 0] and r.tolist() == [10000.0, -5.0] and term.tolist() == [True, False]
    assert torch.equal(s2[1], x[1]) and a2[1] == 4 and k.tolist() == [1, 1]
    with pytest.raises(ValueError, match="needs the demonstrations"):
        tiny_agent(manager=ManagerConfig(order=2, replay=1)).build(2, 5, torch.Generator())
    agent = SkillChainingAgent.after_replay(FULL, [demo], tiny_agent().config, passes=1)
    assert agent.config.manager.replay == 1 and agent.config.order == 2
    man = agent.build(2, 5, torch.Generator())
    phi = man.features(x)
    gain = man.q.alpha * (man.q.step_scales * phi * phi).sum(1)  # one update from zero weights
    q_last = 10000.0 * gain[1]
    phi01 = man.q.alpha * (man.q.step_scales * phi[0] * phi[1]).sum()
    q_first = (-5.0 + q_last) * gain[0]  # its target bootstraps from the updated last step
    q = man.q.q_values(phi, torch.zeros(2, dtype=torch.long))
    torch.testing.assert_close(q[:, 4].double(), torch.stack([10000.0 * phi01, q_last]).double(), rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(q[0, 0].double(), q_first.double(), rtol=1e-5, atol=1e-3)


def test_each_run_replays_its_own_demonstrations_as_if_alone():
    x = torch.tensor([[0.2, 0.5, 0.0, 0.0], [0.3, 0.5, 0.1, 0.0]])
    a = {"observation": x, "action": torch.tensor([0, 4]), "reward": torch.tensor([-5.0, 10000.0])}
    b = {"observation": x.flip(0), "action": torch.tensor([1, 2]), "reward": torch.tensor([-1.0, 10000.0])}
    cfg = tiny_agent().config
    both = SkillChainingAgent.after_replay(FULL, [a, b, a], cfg, passes=2, demonstration_runs=[[0, 2], [1], [0, 2]])
    man = both.build(3, 5, torch.Generator())
    alone = [SkillChainingAgent.after_replay(FULL, d, cfg, passes=2).build(1, 5, torch.Generator())
             for d in ([a, a], [b])]
    for run, ref in ((0, alone[0]), (1, alone[1]), (2, alone[0])):  # up to float32 rounding of other batch sizes
        torch.testing.assert_close(man.q.weight[run], ref.q.weight[0])
    assert not torch.allclose(man.q.weight[0], man.q.weight[1])
    with pytest.raises(ValueError, match="one list of runs in"):
        SkillChainingAgent.after_replay(FULL, [a], cfg, demonstration_runs=[[3]]).build(3, 5, torch.Generator())


# ---------------------------------------------------------------------- pre-learned skills
def test_prelearned_skills_are_cached_by_config_and_start_with_a_fresh_manager(tmp_path, monkeypatch):
    from cst_torchrl.agents import prelearned

    agent = tiny_agent(manager=ManagerConfig(order=2, replay=0, epsilon=0.5, initial_value=3.0))
    kw = dict(runs=2, episodes=2, seed=1, cache_dir=tmp_path, env_id="tiny", max_episode_steps=60)
    path = prelearn(agent, tiny_pinball(2), **kw)
    _, saved = load_agent(path)
    monkeypatch.setattr(prelearned, "train", lambda *a, **k: pytest.fail("the cache was not used"))
    assert prelearn(agent, tiny_pinball(2), **kw) == path
    other = tiny_agent(manager=agent.config.manager, gestation=3)
    with pytest.raises(pytest.fail.Exception):
        prelearn(other, tiny_pinball(2), **kw)  # another config: another key, so it would train
    man = PrelearnedAgent.from_file(path).build(2, 5, torch.Generator())
    o, so = man.options.state_dict(), saved.options.state_dict()
    assert all(torch.equal(o[k], so[k]) for k in so)  # the pre-learned options, as saved
    w = man.q.weight
    assert bool((w[..., 0] == 3.0).all()) and not w[..., 1:].any()  # the manager starts afresh
    assert saved.q.weight[..., 1:].any()
    with pytest.raises(ValueError, match="pre-learned for 2 runs"):
        PrelearnedAgent.from_file(path).build(3, 5, torch.Generator())


def test_resume_mid_chain_equals_an_uninterrupted_run(tmp_path):
    from cst_torchrl.agents import train

    kw = dict(episodes=6, runs=2, seed=1, max_episode_steps=100, progress=False)
    ref = train(tiny_agent(), tiny_pinball(2, seed=1), **kw)
    part = train(tiny_agent(), tiny_pinball(2, seed=1), checkpoint_path=tmp_path / "run.pt", stop_after_steps=500, **kw)
    assert part.manager.options.active.any() and torch.isnan(part.returns).any()  # stopped with options grown
    out = train(tiny_agent(), tiny_pinball(2, seed=7), checkpoint_path=tmp_path / "run.pt", resume=True, **kw)
    assert torch.equal(out.returns, ref.returns)
    sd, sd2 = ref.manager.state_dict(), out.manager.state_dict()
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)
    sd0 = part.manager.options.state_dict()
    assert not all(torch.equal(sd0[k], sd2[f"options.{k}"]) for k in sd0)  # the options went on learning


def _state(tr):
    """Everything a training run holds: learners, log, generator, the env's balls."""
    out = dict(tr.manager.state_dict())
    out |= {f"log.{k}": v for k, v in tr.log.state_dict().items()}
    out["generator"], out["balls"] = tr.generator.get_state(), tr.td.get("state").clone()
    return out


def _same(a, b):
    """Equal, bit for bit, NaN where NaN (unfinished episodes)."""
    if a.is_floating_point() and b.is_floating_point():
        return a.shape == b.shape and torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num())
    return torch.equal(a, b)


#: Digests of every learner tensor, log entry, generator state and ball at the end of each variant's
#: run below, on each backend, as the implementation before the one-step loop gave them (its
#: compiled skill-chaining step for the kernels, its general step under its torch reference for
#: torch): the loop keeps its numbers bit for bit (``benchmarks/bench_step.py --against`` checks
#: the same on PinBall itself).
RUN_DIGESTS = {
    "numba": {"one env a run": "71df08442280abe1", "two envs a run": "3706e243f0af8597",
              "options frozen": "cbe162724b81702c", "greedy": "0befd928b2893e2d", "pre-learned": "db9fc65c28c901e4"},
    "torch": {"one env a run": "7712dbbf86ffaf2d", "two envs a run": "f604d82c5175978e",
              "options frozen": "a863b74719811de2", "greedy": "9bbddb8d7a922758", "pre-learned": "b95f4075a8120dfd"},
}


def _machine() -> tuple:
    """What the digests' float arithmetic depends on beyond the code: the CPU's architecture and
    vector width (numba and torch vectorise to it), torch and numba."""
    import platform

    import numba

    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        flags = ""
    return platform.machine(), " avx512f" in flags, torch.__version__, numba.__version__


#: The machine the digests are of (this project's CI and development machines).
DIGEST_MACHINE = ("x86_64", True, "2.13.0+cpu", "0.68.1")


def _digest(st):
    import hashlib

    h = hashlib.sha256()
    for k in sorted(st):
        t = st[k].contiguous()
        h.update(k.encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("variant", ["one env a run", "two envs a run", "options frozen", "greedy", "pre-learned"])
@pytest.mark.skipif(_machine() != DIGEST_MACHINE, reason="the digests are of another machine's float arithmetic")
def test_whole_runs_keep_their_numbers_on_both_backends(variant, backend, tmp_path):
    """Whole skill-chaining runs end with every number as before (:data:`RUN_DIGESTS`). The first
    two go through option creation, gestation, maturity, executions and episode ends; the others:
    options that do not learn (alpha 0), greedy acting (TorchRL's deterministic exploration), and
    agents that start from a pre-learning file."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    runs, E, episodes = 2, 2 if variant == "two envs a run" else 1, 20
    agent = tiny_agent(alpha=0.0) if variant == "options frozen" else tiny_agent()
    if variant in ("greedy", "pre-learned", "options frozen"):
        episodes = 8
    if variant == "pre-learned":
        agent = PrelearnedAgent.from_file(prelearn(tiny_agent(), tiny_pinball(2), 2, 10, seed=5, cache_dir=tmp_path,
                                                   env_id="tiny", max_episode_steps=200))
    tr = Trainer(agent, tiny_pinball(runs * E), episodes=episodes, runs=runs, seed=3, envs_per_run=E,
                 max_episode_steps=200, backend=backend)
    with set_exploration_type(ExplorationType.DETERMINISTIC if variant == "greedy" else ExplorationType.RANDOM):
        while not tr.finished:
            tr.step()
    o = tr.manager.options
    assert o.active.any()
    if variant in ("one env a run", "two envs a run"):  # options grew, executed and matured, in chains
        assert o.mature.any() and (o.successes > 0).any() and (o.run_parent >= 0).any()
        assert tr.log.option_successes.sum() > 0
    assert _digest(_state(tr)) == RUN_DIGESTS[backend][variant]


def test_a_checkpoint_resumes_exactly_and_one_of_step_0_resets_a_used_trainer(tmp_path):
    from cst_torchrl.agents import train
    from cst_torchrl.agents.loop import CHECKPOINT_FORMAT, CHECKPOINT_VERSION

    def load(tr, path):
        tr.load_state_dict(read_checkpoint(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION), str(path))

    kw = dict(episodes=6, runs=2, seed=1, max_episode_steps=100, progress=False)
    ref = train(tiny_agent(), tiny_pinball(2, seed=1), **kw)
    for at in (1, 400):
        path = tmp_path / f"run-{at}.pt"
        tr = Trainer(tiny_agent(), tiny_pinball(2, seed=1), 6, 2, seed=1, max_episode_steps=100)
        for _ in range(at):
            tr.step()
        assert tr.manager.options.active.any() == (at > 1)
        tr.save(path)
        tr2 = Trainer(tiny_agent(), tiny_pinball(2, seed=7), 6, 2, seed=1, max_episode_steps=100)
        load(tr2, path)
        for t in (tr, tr2):  # the resumed run, and the one that saved going on
            while not t.finished:
                t.step()
            assert torch.equal(t.log.returns, ref.returns)
            sd, sd2 = ref.manager.state_dict(), t.manager.state_dict()
            assert all(torch.equal(sd[k], sd2[k]) for k in sd)
    fresh = Trainer(tiny_agent(), tiny_pinball(2, seed=1), 6, 2, seed=1, max_episode_steps=100)
    fresh.save(tmp_path / "zero.pt")
    used = Trainer(tiny_agent(), tiny_pinball(2, seed=1), 6, 2, seed=1, max_episode_steps=100)
    for _ in range(50):
        used.step()
    assert (used.state.choice >= 0).all()
    load(used, tmp_path / "zero.pt")
    assert not used._started and (used.state.choice == -1).all() and (used.state.option == -1).all()
    while not used.finished:
        used.step()
    assert torch.equal(used.log.returns, ref.returns)
    sd, sd2 = ref.manager.state_dict(), used.manager.state_dict()
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)


def test_growth_on_the_kernels_creates_what_the_torch_path_creates():
    """``GrowingOptionSet.grow`` through its kernel (record and events in one call) and through
    torch on random transitions of 3 runs with mature, gestating and free slots: the same options
    from the same rows, none from inside a set."""
    g = torch.Generator().manual_seed(4)
    B = 90
    run = torch.arange(B) % 3
    s, s2 = (torch.rand(B, 4, generator=g) * torch.tensor([1.0, 1.0, 0.0, 0.0]) for _ in range(2))
    s2[:30, 0] = s[:30, 0] = 0.9  # rows inside run's mature set x >= 0.6 at both states: no option
    goal, rows = torch.rand(B, generator=g) < 0.2, torch.rand(B, generator=g) < 0.9
    goal[30::3] = True  # run 0 enters the goal, which has no room for a third root
    made = []
    for backend in ("numba", "torch"):
        o = options(runs=3, capacity=4, rows=B, generator=torch.Generator().manual_seed(1), backend=backend)
        for r in range(3):
            o.active[r, :2] = True
            o.run_parent[r, :2] = torch.tensor([-1, 0])
            set_region(o, r, 0, 0.6)  # mature
            set_region(o, r, 1, 0.3 + 0.2 * r)
        o.gestating[1, 1] = True  # run 1's second option still gestates
        o.active[2, 2] = True  # run 2: three options, one free slot
        o.run_parent[2, 2] = 1
        set_region(o, 2, 2, 0.95)
        o.active[0, 2] = True  # run 0: a second root, so no room at the goal
        set_region(o, 0, 2, 0.99)
        o.grow(Observed(s, run), Observed(s2, run), goal, rows)
        made.append(o.state_dict())
    for k in made[0]:  # the same options, records and data; the first fits' weights up to rounding
        if k.endswith("weight"):
            torch.testing.assert_close(made[0][k], made[1][k], rtol=1e-4, atol=1e-4)
        else:
            assert torch.equal(made[0][k], made[1][k]), k
    assert int(made[0]["active"].sum()) > 8  # options were created ...
    assert not bool(made[0]["active"][:, 3].all())  # ... not in every slot
