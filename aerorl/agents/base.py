"""The shared base of DDPG, TD3 and SAC: actor, critics, target networks, optimisers, I/O.

Conventions (Stable-Baselines3's structure, CleanRL's readability):

- Every tensor carries a leading member axis of size E (E = 1 for a single run): observations
  ``(E, B, obs_dim)``, actions ``(E, B, act_dim)``, rewards and flags ``(E, B)``. Losses are summed
  over members of per-member means, so member e's gradients depend on member e's data only.
- The networks act in the normalised action space [-1, 1]; ``act`` maps to the environment's
  bounds and ``normalize_action`` maps back (what the replay buffer stores).
- ``update(batch, mask)`` performs one gradient step of every member (or of those where ``mask``
  is true) and returns a dict of per-member metric tensors of shape (E,) (NaN for a member a
  metric does not apply to at this step, e.g. TD3's actor loss between delayed updates).
- Critic targets bootstrap through time-limit truncation: the batch's ``terminated`` flag alone
  stops the bootstrap.
"""

from __future__ import annotations

import copy
import functools
import types
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence, Union

import numpy as np
import torch

from aerorl.agents.networks import Critics, EnsembleMLP, layer_params, mlp_backward, mlp_forward_saving
from aerorl.agents.optim import MemberAdam
from aerorl.errors import ConfigError, require
from aerorl.kinds import Integer, Number, Positive, Sizes, check_fields, device_setting, members_setting, setting

if TYPE_CHECKING:
    import gymnasium as gym

    from aerorl.training.learner import Callback

#: What an agent is built from: a Gymnasium env, a function that makes one (needed for members > 1
#: in :meth:`OffPolicyAgent.learn`), a registered Gymnasium id, a Gymnasium SyncVectorEnv (one
#: member per sub-env), or the observation size (then ``act_dim`` is given too).
EnvLike = Union["gym.Env", Callable[[], "gym.Env"], str, "gym.vector.VectorEnv", int]

#: Stable-Baselines3's policy names: ``SAC("MlpPolicy", env)`` is ``SAC(env)`` (MLP networks are the
#: only kind these agents have; ``hidden_sizes`` sets their widths); the others are refused.
SB3_POLICIES = ("MlpPolicy", "CnnPolicy", "MultiInputPolicy")


class _SubEnvs:
    """The env factory of an agent built from a SyncVectorEnv of n sub-envs: sub-env 0 is the
    agent's ``env``, and the n - 1 calls the learner makes (one per further member) return sub-envs
    1 .. n - 1 in turn, again from sub-env 1 when it builds its envs anew."""

    def __init__(self, envs: list) -> None:
        self.envs, self.calls = list(envs), 0

    def __call__(self):
        env = self.envs[1 + self.calls % (len(self.envs) - 1)]
        self.calls += 1
        return env


def _vector_alternatives(n: int) -> str:
    return (f"a SyncVectorEnv without vector wrappers (gymnasium.make_vec(id, {n}, vectorization_mode='sync'), "
            f"wrappers of the sub-envs in make_vec(..., wrappers=[...])), or a function returning a new env with "
            f"members={n} (SAC(lambda: gymnasium.make(id), members={n})): aerorl steps each member's env itself, "
            "in this process")


class class_or_instance_method:
    """A method that receives the class when called on the class and the instance when called on an
    instance (``SAC.load(path)`` builds an agent; ``agent.load(path)`` loads into ``agent``)."""

    def __init__(self, func: Callable) -> None:
        self.func = func
        functools.update_wrapper(self, func)

    def __get__(self, obj, cls=None):
        return types.MethodType(self.func, cls if obj is None else obj)


def _is_vector_env(env) -> bool:
    import gymnasium as gym

    return isinstance(env, gym.vector.VectorEnv)


def box_spaces(env) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(obs_dim, act_dim, action low, action high) of a Gymnasium env with 1-D Box spaces."""
    import gymnasium as gym

    obs_space, act_space = getattr(env, "observation_space", None), getattr(env, "action_space", None)
    require(isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1,
            "env.observation_space", "a 1-D Box", obs_space)
    require(isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1,
            "env.action_space", "a 1-D Box with finite bounds", act_space)
    return int(obs_space.shape[0]), int(act_space.shape[0]), act_space.low, act_space.high


@dataclass
class AgentConfig:
    """Hyper-parameters shared by the three agents. Defaults are the paper's (Section 3.2).

    Attributes:
        hidden_sizes: hidden layer widths of every network (paper baseline: [32, 32]).
        actor_lr, critic_lr: Adam learning rates (paper: 1e-3).
        gamma: discount factor (paper: 0.99).
        tau: Polyak averaging coefficient of the target networks (paper: 0.005).
        batch_size: transitions per gradient step and member (paper: 64); read by the trainer.
        members: E, independent networks trained side by side (1 for a single run).
        device: torch device, e.g. "cpu" or "cuda".
    """

    hidden_sizes: Sequence[int] = setting((32, 32), Sizes())
    actor_lr: float = setting(1e-3, Positive("a learning rate"))
    critic_lr: float = setting(1e-3, Positive("a learning rate"))
    gamma: float = setting(0.99, Number(0.0, 1.0, hi_open=True, what="a discount factor"))
    tau: float = setting(0.005, Number(0.0, 1.0, lo_open=True, what="a Polyak coefficient"))
    batch_size: int = setting(64, Integer(1, what="transitions per gradient step"))
    members: int = members_setting()
    device: str = device_setting()

    # fields that the training configuration sets at its top level (members=, device=), not under agent.
    run_level = ("members", "device")

    def validate(self, prefix: str = "agent.") -> None:
        """Check every field (ConfigError naming ``prefix + field``); subclasses add their rules across fields."""
        check_fields(self, prefix)


def _flat_params(module: torch.nn.Module, members: int | None = None):
    """(the flat tensor that owns the module's parameters, its MemberExpander for E members or None).

    ``module``: an EnsembleMLP or Critics (see aerorl.agents.networks)."""
    return module.flat, None if members is None else module.member_expander(members)


def polyak_update(online: torch.nn.Module, target: torch.nn.Module, tau: float, mask: torch.Tensor | None = None) -> None:
    """theta_target <- theta_target + tau (theta - theta_target), per member where ``mask``.

    A parameter of leading size k * E holds member e in rows e*k .. e*k + k - 1 (twin critics).
    Both modules' parameters are views of one flat tensor each (see aerorl.agents.networks), so this
    is a single kernel.
    """
    with torch.no_grad():
        E = None if mask is None or mask.numel() == 1 else mask.numel()
        src, index = _flat_params(online, E)
        tgt, _ = _flat_params(target)
        if mask is None or bool(mask.all()):  # tau * 1 is tau: the scalar weight, bit-identical
            tgt.lerp_(src, tau)
        else:
            w = tau * mask.to(tgt.dtype).reshape(-1)
            tgt.lerp_(src, w if index is None else index.expand(w.view(1, -1))[0])


def _algorithms() -> dict:
    """{class name: class} of the agents of this library (DDPG, TD3, SAC): the classes an agent file
    may name. Found among OffPolicyAgent's subclasses, so that this module imports none of them."""
    out, todo = {}, list(OffPolicyAgent.__subclasses__())
    while todo:
        c = todo.pop()
        todo += c.__subclasses__()
        if c.__module__.startswith("aerorl.agents."):
            out[c.__name__] = c
    return out


class OffPolicyAgent:
    """Actor-critic agent with target networks over E members. Subclasses define the update."""

    n_critics = 1
    actor_outputs = 1  # actor output width per action dimension (SAC: mean and log-std)
    config_class = AgentConfig

    def __init__(self, env: EnvLike, act_dim: int | None = None, action_low: Any = None, action_high: Any = None,
                 config: AgentConfig | None = None, seed: int = 0, **overrides: Any) -> None:
        """Build the agent for ``env`` (a Gymnasium env with 1-D Box observation and action spaces, or
        a function returning a new such env, which :meth:`learn` needs for ``members`` > 1), or for
        observations of ``env`` values (an int) and actions of ``act_dim`` values in
        [``action_low``, ``action_high``] (default [-1, 1]).

        Stable-Baselines3's forms work too: ``SAC("MlpPolicy", env, ...)`` is ``SAC(env, ...)``
        (other policy names are refused); a registered Gymnasium id (``SAC("Pendulum-v1")``) is
        the factory ``gymnasium.make(id)``; a ``SyncVectorEnv`` of n sub-envs
        (``gymnasium.make_vec(id, n)``) gives ``members=n``, member e stepping sub-env e itself
        (the vector env's step, autoreset and vector wrappers are not used; an ``AsyncVectorEnv``
        or a wrapped vector env is refused, naming these alternatives).

        ``config``: the agent's config dataclass (:attr:`config_class`); or its fields as keyword
        arguments (``hidden_sizes=[64, 64], actor_lr=3e-4, members=4, device="cuda"``), every
        default the one documented in docs/agents.md. ``seed`` draws the initial networks and
        everything drawn while training.
        """
        self.env, self.env_factory, self.vector_env = None, None, None
        if isinstance(env, str) and env in SB3_POLICIES:  # Stable-Baselines3's form: SAC("MlpPolicy", env, ...)
            name = type(self).__name__
            require(env == "MlpPolicy", "policy", f"'MlpPolicy' (the agents' networks are MLPs): {name}('MlpPolicy', env) "
                    f"or {name}(env, hidden_sizes=[64, 64])", env)
            require(act_dim is not None and action_low is None and action_high is None, "env",
                    f"given after the policy name: {name}('MlpPolicy', env, seed=0, ...) (or {name}(env, ...))", act_dim)
            env, act_dim = act_dim, None
        if isinstance(env, str):
            import gymnasium as gym

            require(env in gym.registry, "env", "a Gymnasium env, a function returning one, a registered Gymnasium id "
                    "(e.g. 'Pendulum-v1'), a SyncVectorEnv, or obs_dim (an int)", env)
            env = functools.partial(gym.make, env)  # a factory: members > 1 work too
        if _is_vector_env(env):
            n = int(env.num_envs)
            require(env is env.unwrapped and hasattr(env, "envs"), "env", _vector_alternatives(n), env)
            given = config.members if config is not None else overrides.get("members", n)
            require(given == n, "members", f"{n}, the vector env's num_envs (one member per sub-env), or left out", given)
            if config is None:
                overrides["members"] = n
            self.vector_env = env
            if n > 1:  # member 0 steps sub-env 0 (the agent's env), member e sub-env e
                self.env_factory = _SubEnvs(env.envs)
            env = env.envs[0]
        if isinstance(env, (int, np.integer)) and not isinstance(env, bool):
            obs_dim = int(env)
            require(act_dim is not None, "act_dim", "the number of action values, given with obs_dim", act_dim)
        else:
            require(act_dim is None and action_low is None and action_high is None, "act_dim",
                    "not given with an env (its action space gives act_dim and the bounds)", act_dim)
            import gymnasium as gym

            if isinstance(env, gym.Env):
                self.env = env
            elif callable(env):
                self.env_factory = env
                self.env = env()
            else:
                require(False, "env", "a Gymnasium env, a function returning one, a registered Gymnasium id, "
                        "a SyncVectorEnv, or obs_dim (an int)", env)
            obs_dim, act_dim, action_low, action_high = box_spaces(self.env)
        require(int(obs_dim) >= 1 and int(act_dim) >= 1, "obs_dim/act_dim", "integers >= 1", (obs_dim, act_dim))
        obs_dim, act_dim = int(obs_dim), int(act_dim)
        self.seed = int(seed)
        self.num_timesteps = 0  # environment steps per member made by learn()
        self._learner = None
        if config is None:
            fields = self.config_class.__dataclass_fields__
            unknown = sorted(set(overrides) - set(fields))
            require(not unknown, "agent", f"options of {type(self).__name__}: {sorted(fields)}", unknown)
            config = self.config_class(**overrides)
        self.cfg = config
        self.cfg.validate()
        c = self.cfg
        self.obs_dim, self.act_dim, self.members = obs_dim, act_dim, int(c.members)
        self.device = torch.device(c.device)
        low = -np.ones(act_dim) if action_low is None else np.broadcast_to(np.asarray(action_low, dtype=np.float64), (act_dim,))
        high = np.ones(act_dim) if action_high is None else np.broadcast_to(np.asarray(action_high, dtype=np.float64), (act_dim,))
        require(bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)), "action space",
                "finite bounds with high > low", (low, high))
        self.action_low, self.action_high = low.astype(np.float32), high.astype(np.float32)
        self.generator = torch.Generator(device=self.device)
        # two streams from one seed: the networks' initial weights, and everything drawn while
        # training (exploration, target noise, batch indices)
        init_seed, run_seed = np.random.SeedSequence(int(seed)).generate_state(2)
        self.generator.manual_seed(int(run_seed))
        init_gen = torch.Generator().manual_seed(int(init_seed))  # parameters are drawn on the CPU, then moved
        hs = list(c.hidden_sizes)
        self.actor = EnsembleMLP(self.members, obs_dim, self.actor_outputs * act_dim, hs, init_gen).to(self.device)
        self.critic = Critics(self.members, self.n_critics, obs_dim, act_dim, hs, init_gen).to(self.device)
        self.critic_target = copy.deepcopy(self.critic)
        for p in self.critic_target.parameters():
            p.requires_grad_(False)
        self.actor_optimizer = MemberAdam(self.actor.parameters(), self.members, lr=c.actor_lr)
        self.critic_optimizer = MemberAdam(self.critic.parameters(), self.members, lr=c.critic_lr)
        self.updates = torch.zeros(self.members, dtype=torch.long, device=self.device)

    # --------------------------------------------------------------------- acting
    def policy(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """Normalised actions in [-1, 1] for observations (E, B, obs_dim). Subclasses define it."""
        raise NotImplementedError

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        """Actions in the environment's bounds.

        ``obs`` is (obs_dim,) for a single member, (E, obs_dim) for one observation per member,
        or (E, B, obs_dim). The result has the same leading shape with act_dim last.
        """
        o = np.asarray(obs, dtype=np.float32)
        self._check_obs_shape(o.shape)
        o = torch.as_tensor(o, device=self.device)
        shape = o.shape[:-1]
        o = o.reshape(self.members, -1, self.obs_dim)
        a = self.policy(o, deterministic).cpu().numpy().reshape(*shape, self.act_dim)
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low)

    def _check_obs_shape(self, shape: tuple) -> None:
        """Refuse observations that :meth:`act` cannot take, naming the shapes it takes."""
        d, E = self.obs_dim, self.members
        if E == 1:
            ok, forms = len(shape) >= 1 and shape[-1] == d, f"({d},) (one observation) or (B, {d}) (a batch of B)"
        else:
            ok = len(shape) >= 2 and shape[0] == E and shape[-1] == d
            forms = f"({E}, {d}) (one observation per member) or ({E}, B, {d}) (B per member)"
        require(ok, "obs.shape", f"expected {forms}: observations of {d} values, {E} member(s)", tuple(shape))

    def normalize_action(self, action) -> np.ndarray:
        """Map environment-space actions to [-1, 1]."""
        a = np.asarray(action, dtype=np.float32)
        return np.clip(2.0 * (a - self.action_low) / (self.action_high - self.action_low) - 1.0, -1.0, 1.0)

    # --------------------------------------------------------------------- learning
    def update(self, batch: dict, mask: torch.Tensor | None = None) -> dict:
        """One gradient step. ``batch``: obs, action, reward, next_obs, terminated (E, B, ...)."""
        raise NotImplementedError

    def td_target(self, reward, terminated, next_value) -> torch.Tensor:
        """y = r + gamma (1 - terminated) V(s'): truncated transitions still bootstrap."""
        return reward + self.cfg.gamma * (1.0 - terminated) * next_value

    def critic_step(self, batch: dict, y: torch.Tensor, mask) -> tuple[torch.Tensor, torch.Tensor]:
        """Regress every critic on the target y (E, B); returns (loss (E,), Q (E, n, B))."""
        # The gradient of sum_e loss_e by hand (see aerorl.agents.networks): no autograd graph.
        with torch.no_grad():
            critic, opt = self.critic, self.critic_optimizer
            layers = layer_params(critic.net)
            q, inputs = mlp_forward_saving(layers, critic.inputs(batch["obs"], batch["action"]))
            E, n = self.members, critic.n
            diff = q.view(E, n, -1) - y.unsqueeze(1)
            loss = diff.square().mean(dim=-1).sum(dim=1)  # (E,): sum over critics of MSE
            mlp_backward(layers, inputs, diff.mul(2.0 / diff.shape[-1]).view(q.shape), opt.grad_views)
            opt.step(mask, opt.grad_flat)
        return loss, q.view(E, n, -1)

    def target_pairs(self) -> list:
        """(online, target) module pairs."""
        return [(self.critic, self.critic_target)]

    # --------------------------------------------------------------------- persistence
    def _modules(self) -> dict:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target}

    def _optimizers(self) -> dict:
        return {"actor_optimizer": self.actor_optimizer, "critic_optimizer": self.critic_optimizer}

    def state_dict(self) -> dict:
        state = {name: m.state_dict() for name, m in self._modules().items()}
        state.update({name: o.state_dict() for name, o in self._optimizers().items()})
        state["updates"] = self.updates.clone()
        state["generator"] = self.generator.get_state()
        state["meta"] = {"algo": type(self).__name__, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                         "members": self.members, "hidden_sizes": list(self.cfg.hidden_sizes)}
        return state

    def load_state_dict(self, state: dict) -> None:
        meta = state.get("meta", {})
        mine = self.state_dict()["meta"]
        if meta != mine:
            raise ValueError(f"checkpoint does not match this agent: checkpoint {meta}, agent {mine}")
        for name, m in self._modules().items():
            m.load_state_dict(state[name])
        for name, o in self._optimizers().items():
            o.load_state_dict(state[name])
        self.updates.copy_(state["updates"])
        self.generator.set_state(state["generator"].cpu())  # RNG states are CPU byte tensors

    def predict(self, obs, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, None]:
        """``(action, None)`` for observation(s) ``obs``: actions in the environment's bounds, as
        :meth:`act` gives them (``deterministic``: the test policy, e.g. SAC's tanh(mean)). The
        second value and the ``state`` and ``episode_start`` arguments stand for a recurrent state,
        which these agents do not have (the shape of Stable-Baselines3's ``predict``)."""
        return self.act(obs, deterministic=deterministic), None  # act refuses a shape, naming the expected one

    def save(self, path: str | Path) -> None:
        """Write the whole agent (networks, targets, optimisers, RNG, hyper-parameters, action bounds)
        to ``path``: a torch file of tensors and plain values only, with ``aerorl.__version__`` and
        the agent file format version (see :mod:`aerorl.agents.io`). ``SAC.load(path)`` rebuilds it."""
        from aerorl.agents.io import save_agent

        save_agent(self, path)

    @class_or_instance_method
    def load(self_or_cls, path: str | Path, env: Any = None, device: str | None = None):
        """Load an agent file written by :meth:`save`.

        On the class (``SAC.load(path)``): a new agent built from the file alone (its class,
        spaces, hyper-parameters and state); ``env`` (a Gymnasium env or a factory) is kept for a
        later :meth:`learn`, ``device`` overrides the saved one. On an agent (``agent.load(path)``):
        the file's state is loaded into that agent, whose class, sizes and members must match it.
        A file that is not an agent file, of another format version, or that does not match is
        refused with a :class:`~aerorl.errors.FileFormatError` naming it. Returns the agent.
        """
        from aerorl.agents.io import load_agent, load_into

        if not isinstance(self_or_cls, type):
            load_into(self_or_cls, path)
            return self_or_cls
        agent = load_agent(path, _algorithms(), cls=None if self_or_cls is OffPolicyAgent else self_or_cls, device=device)
        if env is not None:
            import gymnasium as gym

            probe = env if isinstance(env, gym.Env) else env()
            obs_dim, act_dim, _, _ = box_spaces(probe)
            if (obs_dim, act_dim) != (agent.obs_dim, agent.act_dim):
                raise ConfigError(f"env={probe!r} is not allowed: its spaces give obs_dim={obs_dim}, act_dim={act_dim}; "
                                  f"the agent of {path} has obs_dim={agent.obs_dim}, act_dim={agent.act_dim}")
            agent.env, agent.env_factory = probe, (None if isinstance(env, gym.Env) else env)
        return agent

    def learn(self, total_steps: int | None = None, *, callback: "Callback | Sequence[Callback] | None" = None,
              eval_env: Any = None, eval_freq: int = 0, n_eval_episodes: int = 5, learning_starts: int = 1000,
              buffer_size: int = 100_000, progress_bar: bool = False, tensorboard_log: str | Path | None = None,
              log_interval: int = 100, checkpoint_dir: str | Path | None = None, checkpoint_freq: int = 10_000,
              resume: bool = False, total_timesteps: int | None = None, reset_num_timesteps: bool = False,
              threads: int = 0) -> "OffPolicyAgent":
        """Train on the agent's env for ``total_steps`` more environment steps per member.

        Stable-Baselines3's names work too: ``total_timesteps`` is ``total_steps`` (give one of
        them); ``reset_num_timesteps=True`` first sets :attr:`num_timesteps` back to 0, so that
        ``total_timesteps`` counts from 0 and the ``learning_starts`` random steps come again, and
        restarts the episodes in progress (from their reset seeds); the replay buffer, networks,
        optimisers and update counters are kept. Its default here is False (Stable-Baselines3's is
        True): a later ``learn`` continues the count, as it always has in aerorl.

        ``threads``: ``torch.set_num_threads(threads)`` for this call (the previous count is put
        back at its end); 0 keeps torch's default, which on a few busy cores is often much slower
        for these small networks than 1 (see docs/agents.md).

        Every member steps its own env (``members`` > 1: the agent was built from an env factory,
        one env per member); the first ``learning_starts`` steps (counted over every ``learn``
        call) take uniform random actions and make no gradient step, then each step is followed by
        one gradient step of ``batch_size`` transitions per member from a FIFO replay buffer of
        ``buffer_size`` transitions per member. A later call continues with the same buffer and
        episodes. See :func:`aerorl.training.learner.learn` for evaluation, progress bar,
        TensorBoard, checkpoints and resume, and callbacks. Returns the agent.
        """
        from aerorl.training.learner import learn

        if (total_steps is None) == (total_timesteps is None):
            raise TypeError("learn() takes the number of steps once: learn(total_steps) or learn(total_timesteps=...), "
                            f"got total_steps={total_steps!r}, total_timesteps={total_timesteps!r}")
        total = total_steps if total_timesteps is None else total_timesteps
        ok = isinstance(total, (int, np.integer)) and not isinstance(total, bool) and total >= 0
        require(bool(ok), "total_steps" if total_timesteps is None else "total_timesteps", "an integer >= 0", total)
        require(isinstance(reset_num_timesteps, (bool, np.bool_)), "reset_num_timesteps", "True or False", reset_num_timesteps)
        require(not (reset_num_timesteps and resume), "reset_num_timesteps",
                "False with resume=True (a resume continues the checkpoint's count)", reset_num_timesteps)
        ok = isinstance(threads, (int, np.integer)) and not isinstance(threads, bool) and threads >= 0
        require(bool(ok), "threads", "an integer >= 0 (torch.set_num_threads; 0 keeps torch's default)", threads)
        if reset_num_timesteps:
            self.num_timesteps = 0
            if self._learner is not None:
                self._learner.members.obs = None  # the learner starts its episodes anew
        previous = torch.get_num_threads()
        if threads:
            torch.set_num_threads(int(threads))
        try:
            learn(self, total, callback=callback, eval_env=eval_env, eval_freq=eval_freq,
                  n_eval_episodes=n_eval_episodes, learning_starts=learning_starts, buffer_size=buffer_size,
                  progress_bar=progress_bar, tensorboard_log=tensorboard_log, log_interval=log_interval,
                  checkpoint_dir=checkpoint_dir, checkpoint_freq=checkpoint_freq, resume=resume)
        finally:
            if threads:
                torch.set_num_threads(previous)
        return self

    def actor_state(self, member: int, actor: torch.nn.Module | None = None) -> dict:
        """A copy of one member's parameters of ``actor`` (default: the agent's actor)."""
        return {k: v[member].detach().clone() for k, v in (actor or self.actor).state_dict().items()}

    def load_actor_state(self, member: int, state: dict) -> None:
        with torch.no_grad():
            for k, v in self.actor.state_dict().items():
                v[member].copy_(state[k])

    def member_networks(self, member: int) -> dict:
        """A copy of one member's networks: {module name: {parameter name: its rows of that member}}
        for the actor, the critics and the targets (k rows per member: twin critics k = 2); what
        :meth:`load_member_networks` puts into a member of an agent of the same class and sizes.
        Optimiser states and RNG are not part of it (a run initialised from it starts them fresh)."""
        return self._module_networks(member)

    def _module_networks(self, member: int) -> dict:
        out = {}
        for name, m in self._modules().items():
            out[name] = {}
            for k, v in m.state_dict().items():
                rows = v.shape[0] // self.members
                out[name][k] = v[member * rows:(member + 1) * rows].detach().clone()
        return out

    def load_member_networks(self, member: int, networks: dict) -> None:
        """Set member ``member``'s networks from :meth:`member_networks` of an agent of the same
        class and sizes (any number of members). Raises ValueError naming the first entry that is
        missing, of another shape, or not finite; nothing is changed then."""
        mine = self._module_networks(member)
        for name, params in mine.items():
            theirs = networks.get(name) if isinstance(networks, dict) else None
            if not isinstance(theirs, dict) or set(theirs) != set(params):
                raise ValueError(f"network {name!r}: expected the entries {sorted(params)}, got "
                                 f"{sorted(theirs) if isinstance(theirs, dict) else type(theirs).__name__}")
            for k, v in params.items():
                t = theirs[k]
                if not isinstance(t, torch.Tensor) or t.shape != v.shape:
                    raise ValueError(f"{name}.{k}: expected a tensor of shape {tuple(v.shape)}, got "
                                     f"{tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__}")
                if not bool(torch.isfinite(t).all()):
                    raise ValueError(f"{name}.{k} holds NaN or infinite values")
        with torch.no_grad():
            for name, m in self._modules().items():
                for k, v in m.state_dict().items():
                    rows = v.shape[0] // self.members
                    v[member * rows:(member + 1) * rows].copy_(networks[name][k].to(v.device, v.dtype))

    # --------------------------------------------------------------------- members
    @staticmethod
    def member_seed(seed: int, member: int) -> int:
        """Member i of an agent seeded s has the networks of a single agent seeded s + i."""
        return int(seed) + int(member)

    def seed_members(self, seed: int) -> None:
        """Draw member e's actor and critics as a single agent seeded ``member_seed(seed, e)`` draws
        them (so member e of an ensemble starts as the single run of that seed); targets follow."""
        if self.members == 1:
            return
        from dataclasses import replace

        for e in range(self.members):
            other = type(self)(self.obs_dim, self.act_dim, config=replace(self.cfg, members=1), seed=self.member_seed(seed, e))
            for name in ("actor", "critic"):
                self.copy_member(getattr(self, name), getattr(other, name), e, 0)
        for online, target in self.target_pairs():
            target.load_state_dict(online.state_dict())

    def copy_member(self, dst: torch.nn.Module, src: torch.nn.Module, member: int, src_member: int | None = None) -> None:
        """Copy member ``src_member`` (default ``member``) of module ``src`` into member ``member`` of
        ``dst``: modules of the same layers, whose parameters hold each member in k consecutive rows
        of the leading axis (k = 1; twin critics k = 2); ``src`` may have another number of members."""
        src_member = member if src_member is None else src_member
        with torch.no_grad():
            for p, q in zip(dst.parameters(), src.parameters()):
                k = p.shape[0] // self.members
                p[member * k:(member + 1) * k].copy_(q[src_member * k:(src_member + 1) * k])

    def actor_snapshot(self) -> torch.nn.Module:
        """A frozen copy of the actor, to hold members' policies of past instants (see :meth:`policy_with`)."""
        snapshot = copy.deepcopy(self.actor)
        for p in snapshot.parameters():
            p.requires_grad_(False)
        return snapshot

    @torch.no_grad()
    def policy_with(self, actor: torch.nn.Module, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """:meth:`policy` with ``actor`` (e.g. an :meth:`actor_snapshot`) in place of the agent's actor."""
        online, self.actor = self.actor, actor
        try:
            return self.policy(obs, deterministic)
        finally:
            self.actor = online

    @classmethod
    def from_env(cls, env, **kwargs) -> "OffPolicyAgent":
        """Build an agent for a Gymnasium env with Box observation and action spaces (``cls(env, **kwargs)``)."""
        return cls(env, **kwargs)
