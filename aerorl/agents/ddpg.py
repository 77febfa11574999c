"""DDPG (Lillicrap et al. 2016): deterministic actor, one critic, target networks for both."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch

from aerorl.agents.base import AgentConfig, EnvLike, OffPolicyAgent, polyak_update
from aerorl.agents.networks import layer_params, mlp_backward, mlp_forward_saving
from aerorl.kinds import Number, setting


@dataclass
class DDPGConfig(AgentConfig):
    """DDPG defaults (paper): exploration noise N(0, 0.05) on the normalised action."""

    exploration_noise: float = setting(0.05, Number(0.0, what="a standard deviation on the normalised action"))


class DDPG(OffPolicyAgent):
    """DDPG: a deterministic actor mu(s), one critic Q(s, a), target copies of both (Polyak tau).

    Exploration adds N(0, ``exploration_noise``) to the normalised action. Options and defaults:
    :class:`DDPGConfig` (docs/agents.md). High-level use: ``DDPG(env).learn(50_000)``,
    ``predict(obs, deterministic=True)``, ``save(path)``, ``DDPG.load(path)``; see
    :class:`~aerorl.agents.base.OffPolicyAgent`.
    """

    config_class = DDPGConfig
    n_critics = 1

    def __init__(self, env: EnvLike, act_dim: int | None = None, action_low: Any = None, action_high: Any = None,
                 config: DDPGConfig | None = None, seed: int = 0, **overrides: Any) -> None:
        """See :meth:`OffPolicyAgent.__init__`; ``overrides``: fields of :class:`DDPGConfig`."""
        super().__init__(env, act_dim, action_low, action_high, config=config, seed=seed, **overrides)
        self.actor_target = copy.deepcopy(self.actor)
        for p in self.actor_target.parameters():
            p.requires_grad_(False)

    def target_pairs(self):
        return [*super().target_pairs(), (self.actor, self.actor_target)]

    def _modules(self):
        return {**super()._modules(), "actor_target": self.actor_target}

    def mu(self, obs, actor=None):
        """The deterministic policy mu(s) = tanh(actor(s)) in [-1, 1]."""
        return torch.tanh((self.actor if actor is None else actor).forward(obs))

    def policy(self, obs, deterministic):
        a = self.mu(obs)
        if deterministic or self.cfg.exploration_noise == 0:
            return a
        noise = torch.randn(a.shape, generator=self.generator, device=a.device) * self.cfg.exploration_noise
        return (a + noise).clamp(-1.0, 1.0)

    def next_action(self, next_obs):
        """a' = mu_target(s'). TD3 adds target-policy smoothing here."""
        return self.mu(next_obs, self.actor_target)

    def update(self, batch, mask=None):
        s, r, s2, d = batch["obs"], batch["reward"], batch["next_obs"], batch["terminated"]
        with torch.no_grad():
            q_next = self.critic_target.forward(s2, self.next_action(s2))  # (E, n, B)
            q_next = q_next[:, 0] if q_next.shape[1] == 1 else q_next.amin(dim=1)  # (E, B)
            y = self.td_target(r, d, q_next)
        critic_loss, q = self.critic_step(batch, y, mask)
        self.updates += 1 if mask is None else mask.long()
        metrics = {"critic_loss": critic_loss, "q": q.mean(dim=(1, 2))}
        actor_mask = self.actor_update_mask(mask)
        if actor_mask is not False:
            m = None if actor_mask is True else actor_mask
            actor_loss = self.deterministic_actor_step(s, m)
            polyak_update(self.actor, self.actor_target, self.cfg.tau, m)
            polyak_update(self.critic, self.critic_target, self.cfg.tau, m)
            # members whose actor was not updated report NaN (the trainer averages finite values only)
            metrics["actor_loss"] = actor_loss if m is None else torch.where(m, actor_loss, float("nan"))
        return metrics

    def deterministic_actor_step(self, s, mask):
        """One actor step on the loss -mean Q_1(s, mu(s)) (first critic of each member); returns it (E,).

        The gradient is computed by hand (see aerorl.agents.networks): through the critic with
        respect to its input action only, then through tanh and the actor.
        """
        with torch.no_grad():
            E, n = self.members, self.critic.n
            actor_layers = layer_params(self.actor)
            out, actor_inputs = mlp_forward_saving(actor_layers, s)
            a = torch.tanh(out)
            critic_layers = layer_params(self.critic.net)
            if n > 1:  # the first critic of every member: rows e * n
                critic_layers = [(w.view(E, n, *w.shape[1:])[:, 0], b.view(E, n, *b.shape[1:])[:, 0])
                                 for w, b in critic_layers]
            q, critic_inputs = mlp_forward_saving(critic_layers, torch.cat([s, a], dim=-1))  # (E, B, 1)
            loss = q.squeeze(-1).mean(dim=-1).neg_()
            dq = torch.full_like(q, -1.0 / q.shape[1])
            dx = mlp_backward(critic_layers, critic_inputs, dq, input_grad=True)
            d_out = torch.ops.aten.tanh_backward(dx[..., self.obs_dim:], a)
            opt = self.actor_optimizer
            mlp_backward(actor_layers, actor_inputs, d_out, opt.grad_views)
            opt.step(mask, opt.grad_flat)
        return loss

    def actor_update_mask(self, mask):
        """Which members update their actor and targets this step: all of those updated (DDPG)."""
        return True if mask is None else mask
