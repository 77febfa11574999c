"""SAC (Haarnoja et al. 2018): tanh-squashed Gaussian actor, twin critics, learned temperature."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from aerorl.agents.base import AgentConfig, EnvLike, OffPolicyAgent, polyak_update
from aerorl.agents.networks import layer_params, mlp_backward, mlp_forward_saving
from aerorl.agents.optim import MemberAdam
from aerorl.kinds import Boolean, Number, Optional, Positive, setting

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
_HALF_LOG_2PI, _LOG2 = 0.5 * math.log(2 * math.pi), math.log(2.0)


@dataclass
class SACConfig(AgentConfig):
    """SAC defaults (paper): temperature learned at lr 1e-3 towards entropy -dim(A).

    Attributes:
        alpha_lr: learning rate of log(alpha).
        init_alpha: initial temperature.
        target_entropy: None for -dim(A).
        learn_alpha: False keeps alpha fixed at init_alpha.
    """

    alpha_lr: float = setting(1e-3, Positive("a learning rate"))
    init_alpha: float = setting(1.0, Positive("a temperature"))
    target_entropy: float | None = setting(None, Optional(Number(), "-dim(A)"))
    learn_alpha: bool = setting(True, Boolean())


def squashed_gaussian_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(a) of a = tanh(u), u ~ N(mean, exp(log_std)^2), summed over the action axis.

    Change of variables: log pi(a) = log N(u) - sum log(1 - tanh(u)^2), with the stable form
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """
    z = (u - mean) * torch.exp(-log_std)
    log_normal = -0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return (log_normal - log_det).sum(dim=-1)


def layer_pairs(params) -> list:
    """[(W0, b0), (W1, b1), ...] from the flat parameter list [W0, b0, W1, b1, ...]."""
    return list(zip(params[0::2], params[1::2]))


def _sample_forward(layers, obs, eps):
    """a = tanh(u), u = mean + std eps, and log pi(a) (E, B); also what the backward needs."""
    out, inputs = mlp_forward_saving(layers, obs)
    mean, raw = out.chunk(2, dim=-1)
    log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
    std = torch.exp(log_std)
    u = torch.addcmul(mean, std, eps)
    log_normal = eps.square().mul_(-0.5).sub_(_HALF_LOG_2PI + 2.0 * _LOG2) - log_std
    logp = (log_normal + 2.0 * (u + F.softplus(-2.0 * u))).sum(dim=-1)
    a = torch.tanh(u)
    return a, logp, (inputs, raw, std)


class _SquashedGaussianSample(torch.autograd.Function):
    """(obs, eps, W0, b0, ...) -> (a, log pi(a)) of the SAC actor, with its gradient by hand.

    d log pi / du = 2 tanh(u) (the derivative of 2 (u + softplus(-2u))), d log pi / d log_std = -1
    (the Gaussian term is -eps^2/2 - log_std with eps fixed), da/du = 1 - a^2, du/dmean = 1,
    du/dlog_std = std eps, and the log-std clamp passes gradients inside its bounds only.
    """

    @staticmethod
    def forward(ctx, obs, eps, *params):
        a, logp, (inputs, raw, std) = _sample_forward(layer_pairs(params), obs, eps)
        ctx.n_params = len(params)
        ctx.save_for_backward(a, eps, raw, std, *params, *inputs)
        return a, logp

    @staticmethod
    def backward(ctx, d_a, d_logp):
        a, eps, raw, std, *rest = ctx.saved_tensors
        params, inputs = rest[:ctx.n_params], rest[ctx.n_params:]
        grads = [torch.empty_like(p) for p in params] if any(ctx.needs_input_grad[2:]) else None
        d_obs = _sample_backward(layer_pairs(params), (inputs, raw, std), a, eps, d_a, d_logp, grads,
                                 ctx.needs_input_grad[0])
        return (d_obs, None, *(grads if grads is not None else [None] * len(params)))


def _sample_backward(layers, saved, a, eps, d_a, d_logp, grads, input_grad=False):
    """The backward of :func:`_sample_forward` (see :class:`_SquashedGaussianSample`); parameter
    gradients are written into ``grads`` ([dW0, db0, ...], or None), the observation's returned."""
    inputs, raw, std = saved
    d_logp = d_logp.unsqueeze(-1)
    d_u = torch.ops.aten.tanh_backward(d_a, a).addcmul_(a, d_logp, value=2.0)
    d_raw = (d_u * std).mul_(eps).sub_(d_logp)
    d_raw.masked_fill_((raw < LOG_STD_MIN) | (raw > LOG_STD_MAX), 0.0)
    d_out = torch.cat([d_u, d_raw], dim=-1)
    return mlp_backward(layers, inputs, d_out, grads, input_grad=input_grad)


class SAC(OffPolicyAgent):
    """Soft Actor-Critic: a tanh-squashed Gaussian actor, twin critics with target copies (Polyak
    tau), and a temperature alpha learned towards the entropy ``target_entropy`` (-dim(A)).

    Build it from a Gymnasium env (``SAC(gym.make("Pendulum-v1"))``), from an env factory (needed
    for ``members`` > 1 in :meth:`learn`), or from sizes (``SAC(obs_dim, act_dim, low, high)``);
    options are the fields of :class:`SACConfig` (defaults: the paper's, docs/agents.md), as
    keyword arguments or ``config=SACConfig(...)``. Then ``learn(total_steps)``,
    ``predict(obs, deterministic=True)``, ``save(path)`` and ``SAC.load(path)``; the lower-level
    ``act``, ``update(batch)``, ``state_dict()`` are those of
    :class:`~aerorl.agents.base.OffPolicyAgent`.

    Example::

        import gymnasium as gym
        from aerorl.agents import SAC

        agent = SAC(gym.make("Pendulum-v1"), seed=0).learn(20_000)
        action, _ = agent.predict(obs, deterministic=True)
    """

    config_class = SACConfig
    n_critics = 2
    actor_outputs = 2

    def __init__(self, env: EnvLike, act_dim: int | None = None, action_low: Any = None, action_high: Any = None,
                 config: SACConfig | None = None, seed: int = 0, **overrides: Any) -> None:
        """See :meth:`OffPolicyAgent.__init__`; ``overrides``: fields of :class:`SACConfig`
        (``hidden_sizes``, ``actor_lr``, ``critic_lr``, ``gamma``, ``tau``, ``batch_size``,
        ``members``, ``device``, ``alpha_lr``, ``init_alpha``, ``target_entropy``, ``learn_alpha``)."""
        super().__init__(env, act_dim, action_low, action_high, config=config, seed=seed, **overrides)
        c = self.cfg
        self.target_entropy = -float(self.act_dim) if c.target_entropy is None else float(c.target_entropy)
        self.log_alpha = torch.full((self.members,), math.log(c.init_alpha), device=self.device, requires_grad=True)
        self.alpha_optimizer = MemberAdam([self.log_alpha], self.members, lr=c.alpha_lr)

    def _optimizers(self):
        return {**super()._optimizers(), "alpha_optimizer": self.alpha_optimizer}

    def state_dict(self):
        return {**super().state_dict(), "log_alpha": self.log_alpha.detach().clone()}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])

    def member_networks(self, member: int) -> dict:
        """The base's, and this member's log alpha (shape (1,))."""
        return {**super().member_networks(member), "log_alpha": {"value": self.log_alpha.detach()[member:member + 1].clone()}}

    def load_member_networks(self, member: int, networks: dict) -> None:
        la = networks.get("log_alpha", {}).get("value") if isinstance(networks, dict) and isinstance(networks.get("log_alpha"), dict) else None
        if not isinstance(la, torch.Tensor) or la.shape != (1,) or not bool(torch.isfinite(la).all()):
            raise ValueError(f"log_alpha.value: expected a finite tensor of shape (1,), got {la!r}")
        super().load_member_networks(member, {k: v for k, v in networks.items() if k != "log_alpha"})
        with torch.no_grad():
            self.log_alpha[member:member + 1].copy_(la.to(self.log_alpha.device, self.log_alpha.dtype))

    def distribution(self, obs):
        mean, log_std = self.actor.forward(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs, for_backward: bool = False):
        """Reparameterised a = tanh(mean + std * eps) and its log-probability (E, B).

        The log-probability is :func:`squashed_gaussian_log_prob` with its standardised residual
        (u - mean) / std written as the noise eps it equals (same value and gradient, fewer ops).
        With autograd on, the whole computation is one graph node with a hand-written backward
        (:class:`_SquashedGaussianSample`). With ``for_backward``: no graph, and a third result,
        what :meth:`soft_actor_step` needs to differentiate the sample by hand.
        """
        layers = layer_params(self.actor)
        eps = torch.randn(obs.shape[:-1] + (self.act_dim,), generator=self.generator, device=obs.device)
        if not for_backward and torch.is_grad_enabled() and (
                obs.requires_grad or any(t.requires_grad for pair in layers for t in pair)):
            return _SquashedGaussianSample.apply(obs, eps, *(t for pair in layers for t in pair))
        with torch.no_grad():
            a, logp, saved = _sample_forward(layers, obs, eps)
        return (a, logp, (layers, eps, saved)) if for_backward else (a, logp)

    def policy(self, obs, deterministic):
        if deterministic:
            return torch.tanh(self.distribution(obs)[0])  # test action: tanh(mean)
        # sample(obs)[0] without the log-probability (the same draw and arithmetic)
        mean, log_std = self.distribution(obs)
        eps = torch.randn(mean.shape, generator=self.generator, device=mean.device)
        return torch.tanh(torch.addcmul(mean, torch.exp(log_std), eps))

    def soft_actor_step(self, s, a_pi, logp, saved, alpha, mask):
        """One actor step on the loss mean(alpha log pi - min_k Q_k(s, a_pi)); returns it (E,).

        ``(a_pi, logp, saved)`` is ``self.sample(s, for_backward=True)``. The gradient is computed
        by hand (see aerorl.agents.networks): dLoss/da_pi through the critics with respect to their
        input only, then through the squashed Gaussian and the actor.
        """
        with torch.no_grad():
            E, n, B = self.members, self.critic.n, s.shape[1]
            layers = layer_params(self.critic.net)
            q, inputs = mlp_forward_saving(layers, self.critic.inputs(s, a_pi))
            q = q.view(E, n, B)
            q_min, which = q.min(dim=1)
            actor_loss = (alpha * logp - q_min).mean(dim=-1)
            dq = torch.zeros_like(q).scatter_(1, which.unsqueeze(1), -1.0 / B)  # min's gradient
            dx = mlp_backward(layers, inputs, dq.view(E * n, B, 1), input_grad=True)
            d_a = dx.view(E, n, B, -1)[..., self.obs_dim:].sum(dim=1)
            d_logp = (alpha / B).expand(E, B)
            opt = self.actor_optimizer
            actor_layers, eps, forward_saved = saved
            _sample_backward(actor_layers, forward_saved, a_pi, eps, d_a, d_logp, opt.grad_views)
            opt.step(mask, opt.grad_flat)
        return actor_loss

    def update(self, batch, mask=None):
        s, r, s2, d = batch["obs"], batch["reward"], batch["next_obs"], batch["terminated"]
        alpha = self.log_alpha.detach().exp().unsqueeze(-1)  # (E, 1)
        with torch.no_grad():  # target actions are drawn from the *next* states
            a2, logp2 = self.sample(s2)
            q_next = self.critic_target.forward(s2, a2).amin(dim=1) - alpha * logp2
            y = self.td_target(r, d, q_next)
        critic_loss, q = self.critic_step(batch, y, mask)

        # drawn without a graph: soft_actor_step differentiates it by hand
        a_pi, logp, saved = self.sample(s, for_backward=True)
        actor_loss = self.soft_actor_step(s, a_pi, logp, saved, alpha, mask)  # (E,)

        metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "q": q.mean(dim=(1, 2)),
                   "entropy": -logp.mean(dim=-1)}
        if self.cfg.learn_alpha:
            # alpha_loss = -(log_alpha * (logp + target_entropy)).mean(-1); its gradient, by hand:
            grad = (logp.mean(dim=-1) + self.target_entropy).neg_()
            self.alpha_optimizer.step(mask, [grad])
        metrics["alpha"] = self.log_alpha.detach().exp()
        polyak_update(self.critic, self.critic_target, self.cfg.tau, mask)
        self.updates += 1 if mask is None else mask.long()
        return metrics
