"""What a run's configuration means to its parts: the agent's options, the settings recorded in
results.json, and the part of the configuration that a resume must match."""

from __future__ import annotations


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
    if env.get("physics_model", "low_order") == "cfd":  # the solver's own parameters
        density, substeps = env.cfd.solver.density_ratio, 1
    else:
        density, substeps = env.physics.density_ratio, env.physics.substeps
    return {"hidden_sizes": list(cfg.agent.hidden_sizes), "batch_size": int(cfg.agent.batch_size),
            "buffer_capacity": int(cfg.buffer.capacity), "warmup_episodes": int(cfg.warmup_episodes),
            "c1": float(env.task.c1), "c2": float(env.task.c2), "dense_reward": str(env.task.dense_reward),
            "density_ratio": float(density), "substeps": int(substeps),
            "action_noise": float(env.action_noise), "target": str(env.task.target)}


FREE_ON_RESUME = ("progress", "threads", "checkpoint_every", "tb_loss_every")  # keys a resume may change: not the run's numbers


def run_config(cfg) -> dict:
    """The configuration that determines a run's numbers (what a resume must match)."""
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(cfg, resolve=True)
    for k in FREE_ON_RESUME:
        c.pop(k, None)
    if not c.get("record_training", False):  # as in checkpoints written before the key existed
        c.pop("record_training", None)
    return c
