"""Member handling of the agents: per-member seeds, copying a member, acting with a given actor."""

import pytest
import torch

from aerorl.agents import AGENTS


@pytest.mark.parametrize("name", sorted(AGENTS))
def test_member_e_of_a_seeded_ensemble_is_the_single_agent_of_seed_plus_e(name):
    cls = AGENTS[name]
    ens = cls(6, 1, seed=4, members=3, hidden_sizes=[8, 8])
    ens.seed_members(4)
    for e in range(3):
        single = cls(6, 1, seed=cls.member_seed(4, e), hidden_sizes=[8, 8])
        for mod in ("actor", "critic"):
            for p, q in zip(getattr(ens, mod).parameters(), getattr(single, mod).parameters()):
                k = p.shape[0] // 3
                assert torch.equal(p[e * k:(e + 1) * k], q)
        for online, target in ens.target_pairs():  # targets start as their online networks
            for p, q in zip(online.parameters(), target.parameters()):
                assert torch.equal(p, q)
    assert cls.member_seed(4, 2) == 6


def test_copy_member_copies_that_member_only():
    cls = AGENTS["td3"]  # twin critics: two rows per member
    a = cls(6, 1, seed=0, members=3, hidden_sizes=[8])
    b = cls(6, 1, seed=1, members=3, hidden_sizes=[8])
    before = [p.clone() for p in a.critic.parameters()]
    a.copy_member(a.critic, b.critic, 1)
    for p, q, old in zip(a.critic.parameters(), b.critic.parameters(), before):
        assert torch.equal(p[2:4], q[2:4])
        assert torch.equal(p[:2], old[:2]) and torch.equal(p[4:], old[4:])
        assert not torch.equal(p[2:4], old[2:4])


def test_policy_with_acts_with_the_given_actor_and_puts_the_agent_s_back():
    agent = AGENTS["ddpg"](6, 1, seed=0, members=2, hidden_sizes=[8])
    snapshot = agent.actor_snapshot()
    assert all(not p.requires_grad for p in snapshot.parameters())
    obs = torch.randn(2, 5, 6)
    same = agent.policy_with(snapshot, obs, True)
    assert torch.equal(same, agent.policy(obs, True))
    with torch.no_grad():
        agent.actor.layers[0].weight.add_(1.0)  # the agent learns; the snapshot keeps the old policy
    assert torch.equal(agent.policy_with(snapshot, obs, True), same)
    assert not torch.equal(agent.policy(obs, True), same)
    original = agent.actor

    class Broken(torch.nn.Module):
        def forward(self, x):
            raise RuntimeError("broken")

    with pytest.raises(RuntimeError):
        agent.policy_with(Broken(), obs, True)
    assert agent.actor is original
