"""A run's configuration: its top-level keys (:class:`TrainConfig`), and what the configuration
means to the parts: the agent's options, the settings recorded in results.json, and the part of
the configuration that a resume must match."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from aerorl.buffers.replay import BufferConfig
from aerorl.kinds import CPUS, Boolean, Integer, Optional, Text, check_fields, device_setting, members_setting, setting

SEED_MAX = 2 ** 32 - 1


@dataclass
class TrainConfig:
    """The top-level keys of the training configuration (``python -m aerorl.train KEY=VALUE``);
    ``agent`` and ``env`` are the agents' and the environments' nodes. Defaults: the paper's baseline.

    Attributes:
        seed: drives torch, numpy and the environment; member e of an ensemble has seed ``seed + e``.
        members: E independent members trained together in one process (an ensemble).
        device: the torch device (``cpu``, ``cuda``, ``cuda:1``, ...).
        threads: ``torch.set_num_threads`` (0: torch's default); 1 is fastest for these small networks.
        episodes: training episodes per member.
        warmup_episodes: first episodes with uniform random actions and no gradient step.
        buffer: the replay buffer (:class:`~aerorl.buffers.replay.BufferConfig`).
        checkpoint_every: episodes between checkpoints (0: none; else also on SIGTERM or Ctrl-C); a
            stopped run resumes from the last.
        progress: the progress bar (off in batch jobs: ``progress=false``).
        tb_loss_every: gradient steps per TensorBoard point of the losses (``updates/*``); 0: the
            per-episode means only.
        record_training: member 0's every training step to ``training_paths.npz``, drawn in
            ``training.png`` (the paper's Figures 8-9).
        resume: a run directory: continue that stopped run from its last checkpoint, with its own config.yaml.
        init_from: a finished run's directory: each member starts from that run's final networks of
            its member seed (transfer).
    """

    seed: int = setting(0, Integer(0, SEED_MAX))
    members: int = members_setting()
    device: str = device_setting()
    threads: int = setting(1, Integer(0, CPUS, what="torch threads; 0 keeps torch's default; at most this machine's CPUs",
                                         hi_doc="CPUs"))
    episodes: int = setting(1000, Integer(1, what="training episodes per member"))
    warmup_episodes: int = setting(8, Integer(0, what="episodes of random actions before learning"))
    buffer: BufferConfig = dataclasses.field(default_factory=BufferConfig)
    checkpoint_every: int = setting(50, Integer(0, what="episodes; 0 disables checkpoints"))
    progress: bool = setting(True, Boolean())
    tb_loss_every: int = setting(100, Integer(0, what="gradient steps per TensorBoard point of the losses (updates/*); 0: none"))
    record_training: bool = setting(False, Boolean())
    resume: str | None = setting(None, Optional(Text("a run directory"), "a new run"))
    init_from: str | None = setting(None, Optional(Text("a finished run's directory"), "networks drawn from the seed"))

    def __post_init__(self):
        if isinstance(self.buffer, dict):
            self.buffer = BufferConfig(**self.buffer)
        check_fields(self, "")


def agent_kwargs(cfg) -> dict:
    a = dict(cfg.agent)
    a.pop("name", None)
    a["hidden_sizes"] = list(a["hidden_sizes"])
    a["members"] = int(cfg.members)
    a["device"] = str(cfg.device)
    return a


def key_settings(cfg) -> dict:
    """The settings of a run that the paper's tables vary (recorded in results.json)."""
    env = cfg.env
    cfd = env.get("physics_model", "low_order") == "cfd"
    if cfd:  # the solver's own parameters
        density, substeps = env.cfd.solver.density_ratio, 1
    else:
        density, substeps = env.physics.density_ratio, env.physics.substeps
    out = {"hidden_sizes": list(cfg.agent.hidden_sizes), "batch_size": int(cfg.agent.batch_size),
           "buffer_capacity": int(cfg.buffer.capacity), "warmup_episodes": int(cfg.warmup_episodes),
           "c1": float(env.task.c1), "c2": float(env.task.c2), "dense_reward": str(env.task.dense_reward),
           "density_ratio": float(density), "substeps": int(substeps),
           "action_noise": float(env.action_noise), "target": str(env.task.target)}
    if cfd:  # the named grid of aerorl.cfd.grids the solver runs on ("custom": none of them)
        from omegaconf import OmegaConf

        from aerorl.cfd.grids import grid_name

        out["cfd_grid"] = grid_name(OmegaConf.to_container(env.cfd.solver, resolve=True))
    return out


FREE_ON_RESUME = ("progress", "threads", "checkpoint_every", "tb_loss_every")  # keys a resume may change: not the run's numbers

# Where a CFD run's solver is and what it is told: the user's, never a loaded run folder's (a folder
# received from someone else must not choose where $AERORL_CFD_TOKEN goes, nor where files are
# written). A resumed or evaluated run takes them from this command (null: a local server).
USER_KEYS = ("env.cfd.host", "env.cfd.port", "env.cfd.token", "env.cfd.cache_dir")


def without_user_keys(c: dict) -> dict:
    """``c`` (a plain configuration) without the keys of USER_KEYS (which do not change numbers)."""
    cfd = c.get("env", {}).get("cfd") if isinstance(c.get("env"), dict) else None
    if isinstance(cfd, dict):
        c = {**c, "env": {**c["env"], "cfd": {k: v for k, v in cfd.items() if "env.cfd." + k not in USER_KEYS}}}
    return c


def take_user_keys(loaded, mine) -> str | None:
    """Set the USER_KEYS of the loaded configuration ``loaded`` (a run folder's) to those of
    ``mine`` (this command's configuration or a dict of dotted keys; missing: null). A note naming
    the loaded server address that is not used, or None."""
    from omegaconf import OmegaConf

    if OmegaConf.select(loaded, "env.cfd", default=None) is None:
        return None
    was = {k: OmegaConf.select(loaded, k, default=None) for k in USER_KEYS}
    for k in USER_KEYS:
        v = mine.get(k) if isinstance(mine, dict) else OmegaConf.select(mine, k, default=None)
        if v is not None or k.rsplit(".", 1)[1] in loaded.env.cfd:  # a key the run lacks stays absent (null)
            OmegaConf.update(loaded, k, v, merge=False)
    host, port = was["env.cfd.host"], was["env.cfd.port"]
    now = OmegaConf.select(loaded, "env.cfd.host", default=None), OmegaConf.select(loaded, "env.cfd.port", default=None)
    if host is not None and (host, port) != now:
        return (f"note: the run's configuration names the CFD server {host}:{port}; it is not used (a run folder does not "
                "choose where the CFD token goes): " + ("a local server is started" if now[0] is None else
                                                         f"connecting to {now[0]}:{now[1]}, as this command says"))
    return None


def free_on_resume(cfg) -> tuple:
    """The keys of FREE_ON_RESUME that a resume of ``cfg`` may change: on the CFD, checkpoint_every
    sets where the members are held for a checkpoint (aerorl.training.loop), so it stays."""
    env = cfg.get("env")  # a DictConfig or a plain dict (a checkpoint's, which may hold anything)
    cfd = hasattr(env, "get") and env.get("physics_model", "low_order") == "cfd"
    return tuple(k for k in FREE_ON_RESUME if not (cfd and k == "checkpoint_every"))


def run_config(cfg) -> dict:
    """The configuration that determines a run's numbers (what a resume must match), of a composed
    configuration or of the plain one a checkpoint holds: without the keys a resume may change and
    the user's (USER_KEYS)."""
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    for k in free_on_resume(cfg):
        c.pop(k, None)
    if not c.get("record_training", False):  # as in checkpoints written before the key existed
        c.pop("record_training", None)
    return without_user_keys(c)
