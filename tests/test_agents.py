"""DDPG, TD3 and SAC over a member axis (paper Section 3.2)."""

import copy
import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from aerorl.agents import DDPG, SAC, TD3
from aerorl.agents.optim import MemberAdam
from aerorl.agents.sac import squashed_gaussian_log_prob
from aerorl.errors import ConfigError

torch.set_num_threads(1)

OBS, ACT = 6, 1
TWIN_BUG = ("BUG: twin-critic agents (TD3, SAC) with members > 1 crash in update: the critic's parameters have a "
            "leading axis of E*2 but MemberAdam (and polyak_update with a mask) broadcast per-member factors of "
            "shape (E, 1, ...)")


def cases(algos=(DDPG, TD3, SAC), members=(1, 3)):
    out = []
    for cls in algos:
        for E in members:
            out.append(pytest.param(cls, E, id=f"{cls.__name__}-E{E}"))
    return out


def make(cls, E=1, seed=0, **kw):
    kw.setdefault("hidden_sizes", (8, 8))
    return cls(OBS, ACT, members=E, seed=seed, **kw)


def make_batch(E, B=16, seed=0, terminated=None):
    g = torch.Generator().manual_seed(seed)
    b = {"obs": torch.randn(E, B, OBS, generator=g), "action": torch.rand(E, B, ACT, generator=g) * 2 - 1,
         "reward": torch.randn(E, B, generator=g), "next_obs": torch.randn(E, B, OBS, generator=g),
         "terminated": (torch.rand(E, B, generator=g) < 0.3).float()}
    if terminated is not None:
        b["terminated"] = torch.full((E, B), float(terminated))
    return b


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b))


def member_params(module, e, E):
    """Member e's slice of every parameter (leading axis E, or E * n for n critics per member)."""
    out = []
    for p in module.parameters():
        w = p.shape[0] // E
        out.append(p.detach()[e * w:(e + 1) * w].clone())
    return out


def fwd(mlp, x, idx):
    """Hand forward pass of member ``idx`` of an EnsembleMLP in float64: ReLU hidden layers, linear out."""
    h = x.detach().double()
    for i, layer in enumerate(mlp.layers):
        h = h @ layer.weight.detach()[idx].double() + layer.bias.detach()[idx].double()
        if i < len(mlp.layers) - 1:
            h = torch.relu(h)
    return h


# ----------------------------------------------------------------------------------------- acting
def test_imports():
    from aerorl.agents import DDPG as D, SAC as S, TD3 as T  # noqa: F401
    assert issubclass(T, D)


@pytest.mark.parametrize("cls", [DDPG, TD3, SAC])
def test_act_shapes(cls):
    a1 = make(cls, 1)
    assert a1.act(np.zeros(OBS)).shape == (ACT,)
    assert a1.act(np.zeros((1, OBS))).shape == (1, ACT)
    a3 = make(cls, 3)
    assert a3.act(np.zeros((3, OBS))).shape == (3, ACT)
    assert a3.act(np.zeros((3, 5, OBS))).shape == (3, 5, ACT)
    out = a3.act(np.random.default_rng(0).normal(size=(3, 50, OBS)))
    assert np.all(out >= -1) and np.all(out <= 1)


@pytest.mark.parametrize("cls", [DDPG, TD3, SAC])
def test_actions_rescaled_to_box(cls):
    ag = cls(OBS, ACT, action_low=[0.0], action_high=[4.0], seed=1, hidden_sizes=(8, 8))
    obs = np.random.default_rng(1).normal(size=(1, 200, OBS)).astype(np.float32)
    a = ag.act(obs)
    assert np.all(a >= 0) and np.all(a <= 4) and a.std() > 0
    # deterministic actions: env = 0 + (tanh(.) + 1) * 2, and normalize_action maps back
    det = ag.act(obs, deterministic=True)
    with torch.no_grad():
        mu = ag.policy(torch.as_tensor(obs), True).numpy()
    np.testing.assert_allclose(det, (mu + 1) * 2, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ag.normalize_action(det), mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ag.normalize_action(np.array([[0.0], [1.0], [2.0], [4.0]])),
                               [[-1.0], [-0.5], [0.0], [1.0]])
    assert ag.normalize_action(np.array([9.0]))[0] == 1.0


def test_bad_action_bounds():
    with pytest.raises(ConfigError, match="action space"):
        DDPG(OBS, ACT, action_low=[1.0], action_high=[1.0])


# ----------------------------------------------------------------------------------------- SAC density
@pytest.mark.parametrize("mean,std", [(0.0, 1.0), (0.3, 0.8), (-1.0, 1.5), (2.0, 0.3)])
def test_squashed_gaussian_integrates_to_one(mean, std):
    m, ls = torch.tensor([[mean]], dtype=torch.float64), torch.tensor([[math.log(std)]], dtype=torch.float64)

    def dens(a):
        u = torch.tensor([[math.atanh(a)]], dtype=torch.float64)
        return math.exp(squashed_gaussian_log_prob(u, m, ls).item())

    total, _ = quad(dens, -1 + 1e-12, 1 - 1e-12, limit=200, points=[math.tanh(mean)])
    assert total == pytest.approx(1.0, abs=1e-6)


def test_squashed_gaussian_matches_torch_distributions():
    from torch.distributions import Independent, Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    g = torch.Generator().manual_seed(0)
    mean = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    log_std = torch.randn(4, 50, 2, generator=g, dtype=torch.float64) * 0.5
    u = mean + log_std.exp() * torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    ref = Independent(TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()]), 1)
    np.testing.assert_allclose(squashed_gaussian_log_prob(u, mean, log_std).numpy(),
                               ref.log_prob(torch.tanh(u)).numpy(), rtol=1e-8, atol=1e-8)


def test_squashed_gaussian_histogram_and_stability():
    g = torch.Generator().manual_seed(1)
    mean, std = 0.4, 0.9
    u = mean + std * torch.randn(400000, generator=g, dtype=torch.float64)
    a = torch.tanh(u).numpy()
    hist, edges = np.histogram(a, bins=40, range=(-0.98, 0.98))
    centres = (edges[1:] + edges[:-1]) / 2
    emp = hist / (len(a) * (edges[1] - edges[0]))
    uc = torch.atanh(torch.tensor(centres)).unsqueeze(-1)
    model = squashed_gaussian_log_prob(uc, torch.tensor([[mean]]).double(), torch.tensor([[math.log(std)]]).double())
    np.testing.assert_allclose(emp, np.exp(model.numpy()), rtol=0.06)
    # far in the tail tanh(u) == 1 in float32, yet log(1 - tanh^2 u) = 2 log 2 - 2u - 2 log(1 + e^-2u)
    big = torch.tensor([[20.0]])
    lp = squashed_gaussian_log_prob(big, torch.zeros(1, 1), torch.zeros(1, 1)).item()
    ref = -0.5 * 400 - 0.5 * math.log(2 * math.pi) - (2 * math.log(2) - 40 - 2 * math.log1p(math.exp(-40)))
    assert math.isfinite(lp) and lp == pytest.approx(ref, rel=1e-6)


# ----------------------------------------------------------------------------------------- Polyak
@pytest.mark.parametrize("cls,E", cases())
def test_polyak_averaging_of_targets(cls, E):
    tau = 0.3
    ag = make(cls, E, tau=tau)
    if cls is TD3:
        ag.update(make_batch(E, seed=9))  # update 1: no target update; update 2 below does it
    pairs = [(ag.critic, ag.critic_target)] + ([(ag.actor, ag.actor_target)] if cls is not SAC else [])
    old = [params(t) for _, t in pairs]
    ag.update(make_batch(E, seed=1))
    for (online, target), o in zip(pairs, old):
        for t_new, t_old, p in zip(target.parameters(), o, online.parameters()):
            expected = (1 - tau) * t_old.double() + tau * p.detach().double()
            torch.testing.assert_close(t_new.double(), expected, rtol=0, atol=1e-6)
            assert not torch.equal(t_new, t_old)


def test_ddpg_masked_update_leaves_member_untouched():
    ag = make(DDPG, 3, tau=0.3)
    mods = [ag.actor, ag.critic, ag.actor_target, ag.critic_target]
    before = [member_params(m, 1, 3) for m in mods]
    before0 = [member_params(m, 0, 3) for m in mods]
    ag.update(make_batch(3), mask=torch.tensor([True, False, True]))
    for m, b, b0 in zip(mods, before, before0):
        assert same(member_params(m, 1, 3), b)
        assert not same(member_params(m, 0, 3), b0)
    assert ag.updates.tolist() == [1, 0, 1]
    assert ag.critic_optimizer.steps.tolist() == [1, 0, 1]
    assert all(torch.count_nonzero(t[1]) == 0 for t in ag.critic_optimizer.exp_avg)


# ----------------------------------------------------------------------------------------- TD3
@pytest.mark.parametrize("E", [pytest.param(1, id="E1"),
                               pytest.param(3, id="E3")])
def test_td3_policy_delay(E):
    ag = make(TD3, E, policy_delay=2)
    for k in range(1, 7):
        actor, at, ct, critic = params(ag.actor), params(ag.actor_target), params(ag.critic_target), params(ag.critic)
        m = ag.update(make_batch(E, seed=k))
        due = k % 2 == 0
        assert not same(params(ag.critic), critic)  # the critic learns every update
        assert same(params(ag.actor), actor) != due
        assert same(params(ag.actor_target), at) != due
        assert same(params(ag.critic_target), ct) != due
        assert ("actor_loss" in m) == due or E > 1


def test_td3_target_policy_smoothing():
    ag = make(TD3, 1, hidden_sizes=(16,))
    with torch.no_grad():  # make the target policy saturate for part of the states
        ag.actor_target.layers[-1].weight.mul_(5.0)
    s2 = torch.randn(1, 4000, OBS, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mu = torch.tanh(fwd(ag.actor_target, s2[0], 0)).float()
        a2 = ag.next_action(s2)[0]
    diff = (a2 - mu).abs()
    assert a2.shape == mu.shape
    assert torch.all(a2 >= -1) and torch.all(a2 <= 1)
    assert diff.max() <= 0.5 + 1e-6
    assert diff.max() > 0.49  # noise of std 0.2 exceeds the clip sometimes: clipped exactly at 0.5
    assert (diff > 1e-3).float().mean() > 0.9
    assert torch.any(a2.abs() == 1.0)
    ag0 = make(TD3, 1, hidden_sizes=(16,), target_noise=0.0)
    with torch.no_grad():
        torch.testing.assert_close(ag0.next_action(s2)[0], torch.tanh(fwd(ag0.actor_target, s2[0], 0)).float(),
                                   rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------------------- critic targets
def _hand_q(critics, s, a, e, n):
    x = torch.cat([s, a.double()], dim=-1)
    return torch.stack([fwd(critics.net, x, e * n + i)[..., 0] for i in range(n)])  # (n, B)


@pytest.mark.parametrize("cls,E", cases((DDPG, TD3)))
@pytest.mark.parametrize("all_terminated", [False, True])
def test_ddpg_td3_critic_target_by_hand(cls, E, all_terminated):
    kw = {"target_noise": 0.0} if cls is TD3 else {}
    ag = make(cls, E, gamma=0.9, **kw)
    with torch.no_grad():  # make the target networks differ from the online ones
        for p in list(ag.critic_target.parameters()) + list(ag.actor_target.parameters()):
            p.add_(0.1)
    batch = make_batch(E, seed=3, terminated=1.0 if all_terminated else None)
    n = ag.n_critics
    expected = []
    for e in range(E):
        s, a, r = batch["obs"][e].double(), batch["action"][e], batch["reward"][e].double()
        s2, d = batch["next_obs"][e].double(), batch["terminated"][e].double()
        a2 = torch.tanh(fwd(ag.actor_target, s2, e))
        q2 = _hand_q(ag.critic_target, s2, a2, e, n).min(dim=0).values
        y = r + 0.9 * (1 - d) * q2
        if all_terminated:
            y = r  # terminated transitions do not bootstrap
        q = _hand_q(ag.critic, s, a, e, n)
        expected.append(((q - y) ** 2).mean(dim=1).sum().item())
    m = ag.update(batch)
    assert m["critic_loss"].shape == (E,)
    np.testing.assert_allclose(m["critic_loss"].numpy(), expected, rtol=2e-5)


@pytest.mark.parametrize("E", [pytest.param(1, id="E1"),
                               pytest.param(3, id="E3")])
def test_sac_critic_target_by_hand(E):
    ag = make(SAC, E, gamma=0.95, init_alpha=0.5)
    batch = make_batch(E, seed=4)
    g = torch.Generator()
    g.set_state(ag.generator.get_state())
    n = 2
    expected = []
    eps = torch.randn(E, 16, ACT, generator=g, dtype=torch.float32).double()  # the next-state draw
    for e in range(E):
        s, a, r = batch["obs"][e].double(), batch["action"][e], batch["reward"][e].double()
        s2, d = batch["next_obs"][e].double(), batch["terminated"][e].double()
        out = fwd(ag.actor, s2, e)
        mean, log_std = out[:, :ACT], out[:, ACT:].clamp(-20, 2)
        u = mean + log_std.exp() * eps[e]
        normal = torch.distributions.Normal(mean, log_std.exp())
        logp = (normal.log_prob(u) - torch.log(1 - torch.tanh(u) ** 2)).sum(-1)
        q2 = _hand_q(ag.critic_target, s2, torch.tanh(u), e, n).min(dim=0).values - 0.5 * logp
        y = r + 0.95 * (1 - d) * q2
        q = _hand_q(ag.critic, s, a, e, n)
        expected.append(((q - y) ** 2).mean(dim=1).sum().item())
    m = ag.update(batch)
    np.testing.assert_allclose(m["critic_loss"].numpy(), expected, rtol=1e-4)


# ----------------------------------------------------------------------------------------- SAC
@pytest.mark.parametrize("E", [pytest.param(1, id="E1"),
                               pytest.param(3, id="E3")])
def test_sac_target_actions_from_next_states(E, monkeypatch):
    ag = make(SAC, E)
    seen = []
    orig = ag.sample

    def spy(obs, *args, **kwargs):
        seen.append(obs.detach().clone())
        return orig(obs, *args, **kwargs)

    monkeypatch.setattr(ag, "sample", spy)
    batch = make_batch(E, seed=5)
    ag.update(batch)
    assert len(seen) == 2
    assert torch.equal(seen[0], batch["next_obs"])
    assert torch.equal(seen[1], batch["obs"])


@pytest.mark.parametrize("target,direction", [(-100.0, -1), (100.0, +1)])
def test_sac_alpha_moves_towards_target_entropy(target, direction):
    ag = make(SAC, 1, target_entropy=target, init_alpha=0.2)
    a0 = ag.log_alpha.detach().exp().clone()
    m = ag.update(make_batch(1, seed=6))
    a1 = m["alpha"]
    if direction < 0:
        assert m["entropy"].item() > target and a1.item() < a0.item()
    else:
        assert m["entropy"].item() < target and a1.item() > a0.item()
    # Adam's first step moves log(alpha) by lr: alpha' = alpha exp(-+1e-3)
    assert a1.item() == pytest.approx(0.2 * math.exp(direction * 1e-3), rel=1e-5)


def test_sac_fixed_alpha():
    ag = make(SAC, 1, learn_alpha=False, init_alpha=0.3)
    m = ag.update(make_batch(1))
    assert m["alpha"].item() == pytest.approx(0.3, rel=1e-7)


def test_sac_deterministic_action_is_tanh_mean():
    ag = make(SAC, 1, seed=3)
    obs = np.random.default_rng(2).normal(size=(1, 20, OBS)).astype(np.float32)
    out = fwd(ag.actor, torch.as_tensor(obs[0]), 0)
    np.testing.assert_allclose(ag.act(obs, deterministic=True)[0], torch.tanh(out[:, :ACT]).numpy(), rtol=1e-5,
                               atol=1e-6)
    s1, s2 = ag.act(obs), ag.act(obs)
    assert not np.array_equal(s1, s2)  # stochastic otherwise


def test_ddpg_deterministic_and_exploration():
    ag = make(DDPG, 1, exploration_noise=0.05)
    obs = np.random.default_rng(2).normal(size=(1, 500, OBS)).astype(np.float32)
    mu = torch.tanh(fwd(ag.actor, torch.as_tensor(obs[0]), 0)).numpy()
    np.testing.assert_allclose(ag.act(obs, deterministic=True)[0], mu, rtol=1e-5, atol=1e-6)
    noisy = ag.act(obs)[0]
    d = noisy - mu
    assert 0.04 < d.std() < 0.06 and abs(d.mean()) < 0.01


# ----------------------------------------------------------------------------------------- MemberAdam
def flat_params(*tensors):
    """Parameters with the values of ``tensors``, as consecutive views of one flat tensor (what
    MemberAdam requires, and what an EnsembleMLP allocates)."""
    flat = torch.cat([t.reshape(-1) for t in tensors])
    return [torch.nn.Parameter(v.view(t.shape)) for v, t in zip(flat.split([t.numel() for t in tensors]), tensors)]


def test_member_adam_requires_one_flat_tensor():
    g = torch.Generator().manual_seed(0)
    separate = [torch.nn.Parameter(torch.randn(3, 4, generator=g)), torch.nn.Parameter(torch.randn(3, 2, generator=g))]
    with pytest.raises(ValueError, match="consecutive views of one flat tensor"):
        MemberAdam(separate, 3)
    views = flat_params(*separate)
    opt = MemberAdam(views, 3)
    assert opt.flat.data_ptr() == views[0].data_ptr() and opt.flat.numel() == 18
    opt.step(grads=[torch.ones(3, 4), torch.ones(3, 2)])  # the step moves the parameters themselves
    assert torch.all(views[0].detach() < separate[0].detach()) and torch.all(views[1].detach() < separate[1].detach())


def test_member_adam_equals_torch_adam():
    g = torch.Generator().manual_seed(0)
    p1 = flat_params(torch.randn(3, 4, 5, generator=g), torch.randn(3, 1, 5, generator=g))
    p2 = [torch.nn.Parameter(p.detach().clone()) for p in p1]
    mine, ref = MemberAdam(p1, 3, lr=1e-2), torch.optim.Adam(p2, lr=1e-2)
    for _ in range(6):
        grads = [torch.randn(p.shape, generator=g) for p in p1]
        for p, q, gr in zip(p1, p2, grads):
            p.grad, q.grad = gr.clone(), gr.clone()
        mine.step()
        ref.step()
        for p, q in zip(p1, p2):
            torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-6, atol=1e-6)  # steps are ~1e-2


@pytest.mark.parametrize("masked", [False, True])
def test_member_adam_dead_weights(masked):
    """Entries whose gradient is always 0 (a dead ReLU unit: second moment exactly 0) stay put, and
    the others follow torch.optim.Adam, with and without a mask (the sqrt floor changes nothing)."""
    g = torch.Generator().manual_seed(2)
    p1 = flat_params(torch.randn(2, 6, 3, generator=g))
    p2 = [torch.nn.Parameter(p1[0].detach().clone())]
    mine, ref = MemberAdam(p1, 2, lr=1e-2), torch.optim.Adam(p2, lr=1e-2)
    start = p1[0].detach().clone()
    for _ in range(5):
        gr = torch.randn(2, 6, 3, generator=g)
        gr[:, :2] = 0.0  # two dead rows in every member
        p1[0].grad, p2[0].grad = gr.clone(), gr.clone()
        mine.step(torch.tensor([True, True]) if masked else None)
        ref.step()
    assert torch.equal(p1[0].detach()[:, :2], start[:, :2])
    assert torch.count_nonzero(mine.exp_avg_sq[0][:, :2]) == 0
    torch.testing.assert_close(p1[0].detach(), p2[0].detach(), rtol=1e-6, atol=1e-6)


def test_member_adam_mask():
    g = torch.Generator().manual_seed(1)
    p1 = flat_params(torch.randn(3, 4, 2, generator=g))
    solo = [torch.nn.Parameter(p1[0].detach()[0:1].clone())]
    mine, ref = MemberAdam(p1, 3, lr=1e-2), torch.optim.Adam(solo, lr=1e-2)
    masks = [[True, False, True], [True, False, False], [True, False, True]]
    start1 = p1[0].detach()[1].clone()
    for mk in masks:
        gr = torch.randn(3, 4, 2, generator=g)
        p1[0].grad = gr.clone()
        solo[0].grad = gr[0:1].clone()
        mine.step(torch.tensor(mk))
        ref.step()
        torch.testing.assert_close(p1[0].detach()[0:1], solo[0].detach(), rtol=1e-6, atol=1e-6)
    assert torch.equal(p1[0].detach()[1], start1)
    assert torch.count_nonzero(mine.exp_avg[0][1]) == 0 and torch.count_nonzero(mine.exp_avg_sq[0][1]) == 0
    assert mine.steps.tolist() == [3, 0, 2]


# ----------------------------------------------------------------------------------------- independence
@pytest.mark.parametrize("cls,E", cases(members=(3,)))
def test_member_independence(cls, E):
    a, b = make(cls, E, seed=7), make(cls, E, seed=7)
    for k in range(3):
        base = make_batch(E, seed=10 + k)
        pert = copy.deepcopy(base)
        for key in pert:
            pert[key][1] = pert[key][1] * 0.5 + 0.3
        a.update(base)
        b.update(pert)
    for name in ("actor", "critic", "critic_target") + (("actor_target",) if cls is not SAC else ()):
        ma, mb = getattr(a, name), getattr(b, name)
        for e in (0, 2):
            assert same(member_params(ma, e, E), member_params(mb, e, E)), (name, e)
        assert not same(member_params(ma, 1, E), member_params(mb, 1, E)), name


@pytest.mark.parametrize("cls", [DDPG, TD3, SAC])
def test_same_seed_reproducible(cls):
    a, b, c = make(cls, 1, seed=11), make(cls, 1, seed=11), make(cls, 1, seed=12)
    assert same(params(a.actor), params(b.actor)) and same(params(a.critic), params(b.critic))
    assert not same(params(a.actor), params(c.actor))
    for k in range(3):
        batch = make_batch(1, seed=k)
        ma, mb = a.update(batch), b.update(batch)
        torch.testing.assert_close(ma["critic_loss"], mb["critic_loss"], rtol=0, atol=0)
    obs = np.random.default_rng(0).normal(size=(1, 8, OBS))
    np.testing.assert_array_equal(a.act(obs), b.act(obs))
    assert same(params(a.critic_target), params(b.critic_target))


# ----------------------------------------------------------------------------------------- persistence
@pytest.mark.parametrize("cls,E", cases())
def test_save_load_round_trip(cls, E, tmp_path):
    a = make(cls, E, seed=1)
    for k in range(3):
        a.update(make_batch(E, seed=k))
    a.save(tmp_path / "agent.pt")
    b = make(cls, E, seed=99)
    b.load(tmp_path / "agent.pt")
    obs = np.random.default_rng(0).normal(size=(E, 10, OBS))
    np.testing.assert_array_equal(a.act(obs, deterministic=True), b.act(obs, deterministic=True))
    np.testing.assert_array_equal(a.act(obs), b.act(obs))  # generator restored too
    for k in range(3, 6):
        batch = make_batch(E, seed=k)
        ma, mb = a.update(batch), b.update(batch)
        for key in ma:
            torch.testing.assert_close(ma[key], mb[key], rtol=0, atol=0)
    for name in ("actor", "critic", "critic_target"):
        assert same(params(getattr(a, name)), params(getattr(b, name)))


def test_load_mismatched_checkpoint_raises(tmp_path):
    make(TD3, 1).save(tmp_path / "td3.pt")
    make(DDPG, 1).save(tmp_path / "ddpg.pt")
    with pytest.raises(ValueError, match="does not match"):
        make(DDPG, 1).load(tmp_path / "td3.pt")
    with pytest.raises(ValueError, match="does not match"):
        make(SAC, 1).load(tmp_path / "ddpg.pt")
    with pytest.raises(ValueError, match="does not match"):
        make(DDPG, 1, hidden_sizes=(16, 16)).load(tmp_path / "ddpg.pt")
    with pytest.raises(ValueError, match="does not match"):
        make(DDPG, 3).load(tmp_path / "ddpg.pt")
    with pytest.raises(ValueError, match="does not match"):
        DDPG(OBS + 1, ACT, hidden_sizes=(8, 8)).load(tmp_path / "ddpg.pt")


# ----------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("cls", [DDPG, TD3, SAC])
def test_bad_config(cls):
    with pytest.raises(ConfigError, match="hidden_sizes"):
        cls(OBS, ACT, hidden_sizes=[])
    with pytest.raises(ConfigError, match="hidden_sizes"):
        cls(OBS, ACT, hidden_sizes=[32, 0])
    with pytest.raises(ConfigError, match="no_such_option"):
        cls(OBS, ACT, no_such_option=1)
    for key, value in (("gamma", 1.0), ("tau", 0.0), ("actor_lr", -1e-3), ("members", 0), ("batch_size", 0)):
        with pytest.raises(ConfigError, match=key):
            cls(OBS, ACT, **{key: value})


def test_algorithm_specific_bad_config():
    with pytest.raises(ConfigError, match="policy_delay"):
        TD3(OBS, ACT, policy_delay=0)
    with pytest.raises(ConfigError, match="target_noise"):
        TD3(OBS, ACT, target_noise=-0.1)
    with pytest.raises(ConfigError, match="exploration_noise"):
        DDPG(OBS, ACT, exploration_noise=-1)
    with pytest.raises(ConfigError, match="init_alpha"):
        SAC(OBS, ACT, init_alpha=0.0)
    with pytest.raises(ConfigError, match="exploration_noise"):
        SAC(OBS, ACT, exploration_noise=0.1)  # not a SAC option


# ----------------------------------------------------------------------------------------- flat parameters
def views_of(module):
    """Whether the module's parameters are consecutive views of its ``flat`` tensor, all of it."""
    flat, off = module.flat, 0
    for p in module.parameters():
        if p.data_ptr() != flat.data_ptr() + off * flat.element_size():
            return False
        off += p.numel()
    return off == flat.numel()


@pytest.mark.parametrize("cls,E", cases())
def test_networks_own_one_flat_tensor(cls, E, tmp_path):
    """Every network's parameters are views of its own flat tensor, the one its optimiser steps and
    the Polyak average moves; after load (copies into it) and deepcopy (the copy owns its own)."""
    a = make(cls, E, seed=1)
    nets = [a.actor, a.critic, a.critic_target] + ([a.actor_target] if cls is not SAC else [])
    assert all(views_of(m) for m in nets)
    assert len({m.flat.data_ptr() for m in nets}) == len(nets)
    assert a.actor_optimizer.flat.data_ptr() == a.actor.flat.data_ptr()
    assert a.critic_optimizer.flat.data_ptr() == a.critic.flat.data_ptr()
    for k in range(2):
        a.update(make_batch(E, seed=k))
    a.save(tmp_path / "a.pt")
    b = make(cls, E, seed=2)
    b.load(tmp_path / "a.pt")
    assert all(views_of(m) for m in (b.actor, b.critic, b.critic_target))
    assert torch.equal(b.actor.flat, a.actor.flat) and torch.equal(b.critic_target.flat, a.critic_target.flat)
    c = copy.deepcopy(a.critic)
    assert views_of(c) and c.flat.data_ptr() != a.critic.flat.data_ptr() and torch.equal(c.flat, a.critic.flat)
    with torch.no_grad():
        c.flat.add_(1.0)
    assert torch.equal(c.net.layers[0].bias, a.critic.net.layers[0].bias + 1.0)


def test_conversion_keeps_parameters_views_of_flat():
    a = make(DDPG, 3)
    params = list(a.actor.parameters())
    a.actor.double()
    assert a.actor.flat.dtype == torch.float64 and views_of(a.actor)
    assert all(p is q for p, q in zip(params, a.actor.parameters()))  # the same Parameter objects
