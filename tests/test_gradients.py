"""The hand-written gradients against autograd references written from the papers' equations.

Every update of DDPG, TD3 and SAC computes its gradients by hand (aerorl.agents.networks,
``critic_step``, ``deterministic_actor_step``, ``soft_actor_step``, ``_SquashedGaussianSample``,
the temperature). Each test here builds the loss again from the equations (CleanRL style: plain
``x @ W + b`` layers, no aerorl code on the reference path), differentiates it with autograd in
float64, and compares with the gradient the agent hands to its optimiser (rtol 1e-10), for
E = 1 and E = 3 members, with and without a member mask. With a mask, only the members it selects
are compared, and the others must be left exactly as they were.
"""

import math

import pytest
import torch

from aerorl.agents import DDPG, SAC, TD3
from aerorl.agents.sac import _SquashedGaussianSample

torch.set_num_threads(1)

OBS, ACT, B = 5, 2, 7
RTOL = 1e-10
GAMMA = 0.9
MASKS = {1: [True], 3: [True, False, True]}


@pytest.fixture(autouse=True)
def float64():
    """Agents built here have float64 parameters, optimiser states and noise draws."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def cases(algos):
    return [pytest.param(cls, E, masked, id=f"{cls.__name__}-E{E}-{'mask' if masked else 'all'}")
            for cls in algos for E in (1, 3) for masked in (False, True)]


def make(cls, E, seed=0, **kw):
    return cls(OBS, ACT, members=E, seed=seed, hidden_sizes=(6, 4), gamma=GAMMA, **kw)


def make_batch(E, seed):
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(E, B, OBS, generator=g), "action": torch.rand(E, B, ACT, generator=g) * 2 - 1,
            "reward": torch.randn(E, B, generator=g), "next_obs": torch.randn(E, B, OBS, generator=g),
            "terminated": (torch.rand(E, B, generator=g) < 0.3).double()}


# ----------------------------------------------------------------------------------------- helpers
class Recorder:
    """Wraps an optimiser's ``step(mask, grads)``: records the gradient (one flat tensor) and the mask,
    and, given ``module``, copies of the module's parameters after the step (``self.after``)."""

    def __init__(self, opt, module=None):
        self.calls, self._step, self.module, self.after = [], opt.step, module, None
        opt.step = self

    def __call__(self, mask=None, grads=None):
        if isinstance(grads, torch.Tensor):
            flat = grads.reshape(-1)
        else:
            flat = torch.cat([g.reshape(-1) for g in grads])
        self.calls.append((mask, flat.detach().clone()))
        self._step(mask, grads)
        if self.module is not None:
            self.after = [p.detach().clone() for p in self.module.parameters()]


def leaves(module):
    """Detached copies of a module's parameters, as autograd leaves: the reference's weights."""
    return [p.detach().clone().requires_grad_() for p in module.parameters()]


def mlp(params, x):
    """Q or pi network: h <- relu(h @ W + b) for hidden layers, linear output. params [W0, b0, W1, b1, ...]."""
    n = len(params) // 2
    for i in range(n):
        x = x @ params[2 * i] + params[2 * i + 1]
        if i < n - 1:
            x = torch.relu(x)
    return x


def q_values(critic_params, n, s, a):
    """Q_k(s, a) of each member's n critics, (E, n, B). Row e * n + k of every weight is member e's critic k."""
    x = torch.cat([s, a], dim=-1)
    return torch.stack([mlp([p[k::n] for p in critic_params], x)[..., 0] for k in range(n)], dim=1)


def replay(generator, *shapes):
    """The normal draws the agent will make next, in order (a copy of its generator)."""
    g = torch.Generator()
    g.set_state(generator.get_state())
    return [torch.randn(shape, generator=g) for shape in shapes]


def squashed_gaussian(actor_params, s, eps):
    """a = tanh(u), u = mean + std eps, log pi(a|s) = log N(u; mean, std) - sum log(1 - tanh(u)^2),
    with 1 - tanh(u)^2 = 1 / cosh(u)^2 (exact in float64 far into the tails, unlike 1 - a^2)."""
    mean, log_std = mlp(actor_params, s).chunk(2, dim=-1)
    log_std = log_std.clamp(-20.0, 2.0)
    std = log_std.exp()
    u = mean + std * eps
    log_normal = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    logp = (log_normal + 2 * torch.log(torch.cosh(u))).sum(dim=-1)
    return torch.tanh(u), logp


def members_of(flat, module_or_params, E):
    """Split a flat gradient (the order of the parameters) into per-parameter tensors, rows by member:
    a list over parameters of tensors (E, rows per member, ...)."""
    params = list(module_or_params.parameters()) if hasattr(module_or_params, "parameters") else module_or_params
    out, off = [], 0
    for p in params:
        out.append(flat[off:off + p.numel()].view(E, -1))
        off += p.numel()
    return out


def assert_grads(got_flat, ref_grads, params, E, members, what):
    """The recorded flat gradient equals the reference, for the members in ``members``."""
    got = members_of(got_flat, params, E)
    for i, (g, r) in enumerate(zip(got, ref_grads)):
        r = r.detach().reshape(E, -1)
        g, r = g[members], r[members]
        torch.testing.assert_close(g, r, rtol=RTOL, atol=RTOL * r.abs().max().item(),
                                   msg=lambda m, i=i: f"{what}, parameter {i}: {m}")


def member_rows(module, E):
    return [p.detach().clone().view(E, -1) for p in module.parameters()]


def assert_untouched(before, module, E, members_left, what):
    for i, (b, p) in enumerate(zip(before, member_rows(module, E))):
        assert torch.equal(b[members_left], p[members_left]), f"{what}, parameter {i}: a masked-out member moved"


def split(E, masked):
    """(mask or None, members updated, members left out)."""
    if not masked:
        return None, torch.ones(E, dtype=torch.bool), torch.zeros(E, dtype=torch.bool)
    m = torch.tensor(MASKS[E])
    return m, m, ~m


# ----------------------------------------------------------------------------------------- critic
@pytest.mark.parametrize("cls,E,masked", cases((DDPG, TD3, SAC)))
def test_critic_gradient(cls, E, masked):
    """critic_step of DDPG, TD3 and SAC, with each algorithm's target, over four updates.

    Reference (per member e, summed over members): y = r + gamma (1 - terminated) Q'(s', a'),
    Q' = the target critic (DDPG), min of the twin target critics (TD3, SAC, the latter minus
    alpha log pi(a'|s')), a' = mu'(s') (DDPG), clip(mu'(s') + clip(eps, -0.5, 0.5), -1, 1) with
    eps ~ N(0, 0.2) (TD3's target-policy smoothing), a' ~ pi(.|s') (SAC);
    L = sum_k mean_b (Q_k(s, a) - y)^2. TD3's delayed update: the actor steps only for the
    members whose count of critic updates just reached a multiple of 2 (checked per update,
    with per-member counts that diverge under the mask).

    Deliberately broken once, each: in ``OffPolicyAgent.critic_step`` the output gradient
    ``diff.mul(2.0 / B)`` became ``diff.mul(1.0 / B)``: all 12 cases failed ("critic, update 0,
    parameter 0: Tensor-likes are not close! ... Greatest relative difference: 0.5"). TD3's
    smoothing clip dropped (the ``eps.clamp`` line of ``TD3.next_action``): the 4 TD3 cases failed
    on the critic gradient (greatest relative difference 0.013 to 0.068). TD3's delay
    ``updates % policy_delay == 0`` made ``== 1``: the 4 TD3 cases failed on the actor-step check.
    """
    ag = make(cls, E, seed=1)
    critic_rec = Recorder(ag.critic_optimizer)
    actor_rec = Recorder(ag.actor_optimizer)
    n = ag.n_critics
    # with a mask: the mask and all members alternately, so that TD3's per-member counts diverge
    counts = torch.zeros(E, dtype=torch.long)
    for k in range(4):
        batch = make_batch(E, seed=10 + k)
        mask, on, off = split(E, masked and k % 2 == 0)
        s, a, r, s2, d = (batch[key] for key in ("obs", "action", "reward", "next_obs", "terminated"))
        critic_t = [p.detach() for p in ag.critic_target.parameters()]
        with torch.no_grad():
            if cls is SAC:
                alpha = ag.log_alpha.detach().exp().view(E, 1)
                (eps,) = replay(ag.generator, (E, B, ACT))
                a2, logp2 = squashed_gaussian([p.detach() for p in ag.actor.parameters()], s2, eps)
                q_next = q_values(critic_t, n, s2, a2).min(dim=1).values - alpha * logp2
            else:
                a2 = torch.tanh(mlp([p.detach() for p in ag.actor_target.parameters()], s2))
                if cls is TD3:
                    (eps,) = replay(ag.generator, (E, B, ACT))
                    a2 = (a2 + (0.2 * eps).clamp(-0.5, 0.5)).clamp(-1.0, 1.0)
                q_next = q_values(critic_t, n, s2, a2).min(dim=1).values
            y = r + GAMMA * (1 - d) * q_next
        w = leaves(ag.critic)
        loss = ((q_values(w, n, s, a) - y.unsqueeze(1)) ** 2).mean(dim=-1).sum(dim=1)  # (E,)
        ref = torch.autograd.grad(loss.sum(), w)
        before = member_rows(ag.critic, E)
        metrics = ag.update(batch, mask)

        assert len(critic_rec.calls) == k + 1
        got_mask, got = critic_rec.calls[-1]
        assert (got_mask is None) == (mask is None) and (mask is None or torch.equal(got_mask, mask))
        assert_grads(got, ref, ag.critic, E, on, f"critic, update {k}")
        torch.testing.assert_close(metrics["critic_loss"][on], loss.detach()[on], rtol=RTOL, atol=0)
        assert_untouched(before, ag.critic, E, off, "critic")

        counts += on.long()
        due = on & (counts % 2 == 0) if cls is TD3 else on  # TD3's delayed actor update
        stepped = torch.zeros(E, dtype=torch.bool)  # the members whose actor stepped in this update
        if actor_rec.calls:
            (m, _), = actor_rec.calls
            stepped = torch.ones(E, dtype=torch.bool) if m is None else m
            actor_rec.calls.clear()
        assert torch.equal(stepped, due), (k, stepped, due)


# ----------------------------------------------------------------------------------------- actors
@pytest.mark.parametrize("cls,E,masked", cases((DDPG, TD3)))
def test_deterministic_actor_gradient(cls, E, masked):
    """deterministic_actor_step: L = sum_e -mean_b Q_1(s, mu(s)), mu(s) = tanh(actor(s)), the
    first critic of each member, critic weights held constant.

    Deliberately broken once: in ``DDPG.deterministic_actor_step`` the tanh backward was dropped
    (``d_out = dx[..., self.obs_dim:]`` instead of ``tanh_backward(dx[...], a)``); every case
    failed, 8 of 8 ("actor, parameter 0: Tensor-likes are not close! ... Greatest relative
    difference: 0.95", 0.21 to 9.6 over the cases).
    """
    ag = make(cls, E, seed=2)
    rec = Recorder(ag.actor_optimizer)
    s = make_batch(E, seed=3)["obs"]
    mask, on, off = split(E, masked)
    theta = leaves(ag.actor)
    critic = [p.detach() for p in ag.critic.parameters()]
    loss = -q_values(critic, ag.n_critics, s, torch.tanh(mlp(theta, s)))[:, 0].mean(dim=-1)  # (E,)
    ref = torch.autograd.grad(loss.sum(), theta)
    before = member_rows(ag.actor, E)

    got_loss = ag.deterministic_actor_step(s, mask)

    (got_mask, got), = rec.calls
    assert (got_mask is None) == (mask is None) and (mask is None or torch.equal(got_mask, mask))
    assert_grads(got, ref, ag.actor, E, on, "actor")
    torch.testing.assert_close(got_loss, loss.detach(), rtol=RTOL, atol=0)
    assert_untouched(before, ag.actor, E, off, "actor")
    assert not torch.equal(member_rows(ag.actor, E)[0][on], before[0][on])


def sac_reference(ag, batch, E):
    """The SAC update's actor sample from the equations: (theta leaves, a, log pi, alpha)."""
    _, eps = replay(ag.generator, (E, B, ACT), (E, B, ACT))  # the target action's draw, then the actor's
    theta = leaves(ag.actor)
    a, logp = squashed_gaussian(theta, batch["obs"], eps)
    return theta, a, logp, ag.log_alpha.detach().exp().view(E, 1)


@pytest.mark.parametrize("E,masked", [pytest.param(E, m, id=f"E{E}-{'mask' if m else 'all'}")
                                      for E in (1, 3) for m in (False, True)])
def test_soft_actor_gradient(E, masked):
    """soft_actor_step in SAC.update: L = sum_e mean_b (alpha log pi(a~|s) - min_k Q_k(s, a~)),
    a~ = tanh(mean + std eps) reparameterised, alpha and the critics held constant (the critics as
    updated by this update's critic step, which comes first).

    Deliberately broken once: in ``SAC.soft_actor_step`` the log-probability's upstream gradient
    ``d_logp = alpha / B`` became ``1 / B`` (alpha forgotten; init_alpha = 0.5 here); all 4 cases
    failed ("soft actor, parameter 0: Tensor-likes are not close! ... Greatest relative
    difference" 1.2 to 7.0).
    """
    ag = make(SAC, E, seed=4, init_alpha=0.5)
    rec = Recorder(ag.actor_optimizer)
    critic_rec = Recorder(ag.critic_optimizer, ag.critic)
    batch = make_batch(E, seed=5)
    mask, on, off = split(E, masked)
    theta, a, logp, alpha = sac_reference(ag, batch, E)
    before = member_rows(ag.actor, E)

    metrics = ag.update(batch, mask)

    loss = (alpha * logp - q_values(critic_rec.after, 2, batch["obs"], a).min(dim=1).values).mean(dim=-1)  # (E,)
    ref = torch.autograd.grad(loss.sum(), theta)

    (got_mask, got), = rec.calls
    assert (got_mask is None) == (mask is None) and (mask is None or torch.equal(got_mask, mask))
    assert_grads(got, ref, ag.actor, E, on, "soft actor")
    torch.testing.assert_close(metrics["actor_loss"], loss.detach(), rtol=RTOL, atol=0)
    torch.testing.assert_close(metrics["entropy"], -logp.detach().mean(dim=-1), rtol=RTOL, atol=0)
    assert_untouched(before, ag.actor, E, off, "actor")


@pytest.mark.parametrize("E,masked", [pytest.param(E, m, id=f"E{E}-{'mask' if m else 'all'}")
                                      for E in (1, 3) for m in (False, True)])
def test_temperature_gradient(E, masked):
    """SAC's temperature: L(log alpha) = sum_e -mean_b log alpha_e (log pi(a~|s) + target entropy),
    log pi held constant; Haarnoja et al. (2018b), with log alpha the learned variable.

    Deliberately broken once: in ``SAC.update`` the gradient's sign flip ``.neg_()`` was removed;
    all 4 cases failed ("temperature, parameter 0: ... Greatest relative difference: 2.0").
    """
    ag = make(SAC, E, seed=6, init_alpha=0.7, target_entropy=-0.5)
    rec = Recorder(ag.alpha_optimizer)
    batch = make_batch(E, seed=7)
    mask, on, off = split(E, masked)
    _, _, logp, _ = sac_reference(ag, batch, E)
    log_alpha = ag.log_alpha.detach().clone().requires_grad_()
    loss = -(log_alpha.unsqueeze(-1) * (logp.detach() - 0.5)).mean(dim=-1)
    (ref,) = torch.autograd.grad(loss.sum(), [log_alpha])
    before = ag.log_alpha.detach().clone()

    ag.update(batch, mask)

    (got_mask, got), = rec.calls
    assert (got_mask is None) == (mask is None) and (mask is None or torch.equal(got_mask, mask))
    assert_grads(got, [ref], [ag.log_alpha], E, on, "temperature")
    assert torch.equal(ag.log_alpha.detach()[off], before[off])
    assert not torch.equal(ag.log_alpha.detach()[on], before[on])


# ----------------------------------------------------------------------------------------- sample
@pytest.mark.parametrize("E", [1, 3])
def test_squashed_gaussian_sample_gradient(E):
    """_SquashedGaussianSample: (obs, eps, W0, b0, ...) -> (a, log pi(a)) against the equations
    (``squashed_gaussian`` above), for random upstream gradients of both outputs; the last layer
    is scaled so that some log-stds fall outside the clamp [-20, 2] (no gradient there). Gradients
    of the observation and of every parameter; no member mask applies to this function.

    Deliberately broken once: in ``sac._sample_backward`` the log-std's own term of
    d log pi / d log_std = -1 was dropped (``.sub_(d_logp)`` removed); both cases failed
    ("sample, observation: Tensor-likes are not close! ... Greatest relative difference: 15.3").
    """
    ag = make(SAC, E, seed=8)
    with torch.no_grad():
        ag.actor.layers[-1].weight.mul_(2.0)
        ag.actor.layers[-1].bias[..., ACT:].add_(1.8)  # log-std outputs around the upper bound 2
    g = torch.Generator().manual_seed(9)
    obs = torch.randn(E, 40, OBS, generator=g)
    eps = torch.randn(E, 40, ACT, generator=g)
    d_a, d_logp = torch.randn(E, 40, ACT, generator=g), torch.randn(E, 40, generator=g)

    theta = leaves(ag.actor)
    s_ref = obs.clone().requires_grad_()
    a_ref, logp_ref = squashed_gaussian(theta, s_ref, eps)
    log_std = mlp([p.detach() for p in theta], obs)[..., ACT:]
    assert bool((log_std > 2.0).any()) and bool((log_std < 2.0).any())  # both sides of the clamp
    ref = torch.autograd.grad((a_ref, logp_ref), [s_ref, *theta], (d_a, d_logp))

    params = leaves(ag.actor)
    s = obs.clone().requires_grad_()
    a, logp = _SquashedGaussianSample.apply(s, eps, *params)
    got = torch.autograd.grad((a, logp), [s, *params], (d_a, d_logp))

    torch.testing.assert_close(a, a_ref, rtol=RTOL, atol=0)
    # log pi's value: F.softplus is linear above its threshold 20, so 2 (u + softplus(-2u)) drops
    # 2 log(1 + e^-2|u|) <= 4.2e-9 per action dimension where |u| > 10 (nothing in float32)
    torch.testing.assert_close(logp, logp_ref, rtol=RTOL, atol=ACT * 2 * math.log1p(math.exp(-20.0)))
    for i, (x, r) in enumerate(zip(got, ref)):
        torch.testing.assert_close(x, r, rtol=RTOL, atol=RTOL * r.abs().max().item(),
                                   msg=lambda m, i=i: f"sample, {'observation' if i == 0 else f'parameter {i - 1}'}: {m}")
