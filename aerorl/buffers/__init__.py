"""Replay buffers."""

from aerorl.buffers.replay import BufferConfig, ReplayBuffer

__all__ = ["BufferConfig", "ReplayBuffer"]
