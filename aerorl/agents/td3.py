"""TD3 (Fujimoto et al. 2018): DDPG with twin critics, target-policy smoothing, delayed updates."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from aerorl.agents.ddpg import DDPG, DDPGConfig
from aerorl.kinds import Integer, Number, setting


@dataclass
class TD3Config(DDPGConfig):
    """TD3 defaults (paper): smoothing noise 0.2 clipped at 0.5, actor every 2 critic updates."""

    target_noise: float = setting(0.2, Number(0.0, what="a standard deviation"))
    target_noise_clip: float = setting(0.5, Number(0.0, what="a bound on the smoothing noise"))
    policy_delay: int = setting(2, Integer(1, what="critic updates per actor update"))


class TD3(DDPG):
    """TD3: DDPG with twin critics (the smaller target), target-policy smoothing (clipped noise on
    the target action) and an actor and target update every ``policy_delay`` critic updates.

    Options and defaults: :class:`TD3Config` (docs/agents.md). Same constructor and high-level
    methods as :class:`~aerorl.agents.ddpg.DDPG` (``TD3(env).learn(...)``, ``TD3.load(path)``).
    """

    config_class = TD3Config
    n_critics = 2

    def next_action(self, next_obs):
        """a' = clip(mu_target(s') + clip(eps, -c, c), -1, 1), eps ~ N(0, target_noise)."""
        a = self.mu(next_obs, self.actor_target)
        eps = torch.randn(a.shape, generator=self.generator, device=a.device) * self.cfg.target_noise
        eps = eps.clamp(-self.cfg.target_noise_clip, self.cfg.target_noise_clip)
        return (a + eps).clamp(-1.0, 1.0)

    def actor_update_mask(self, mask):
        """Members whose critic-update count just reached a multiple of policy_delay."""
        due = self.updates % self.cfg.policy_delay == 0
        if mask is not None:
            due = due & mask
        if not bool(due.any()):  # nobody is due: skip the actor step (it draws no random number)
            return False
        return True if mask is None and self.members == 1 else due
