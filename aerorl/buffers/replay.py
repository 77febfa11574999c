"""A preallocated FIFO replay buffer with one ring per member.

Each member's ring holds up to ``capacity`` transitions (obs, action, reward, next_obs,
terminated); once full, the oldest transition is overwritten. Sampling is uniform over the
transitions a member holds. All members' rings live in one tensor of shape
(E, capacity, row) on the agent's device, so a batched sample is a single gather.

File format (``save``/``load``): a NumPy ``.npz`` archive without pickled objects, holding
``format_version`` (int), ``capacity``, ``obs_dim``, ``act_dim`` (ints), ``size`` and ``pos``
(int arrays of shape (E,): transitions held, next write position) and ``data`` (float32,
(E, max(size), row): the rings' first max(size) rows as stored, i.e. the oldest transition of a
full ring is at ``pos``). A row is obs, action, reward, next_obs, terminated.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aerorl.errors import FileFormatError, require
from aerorl.kinds import Integer, check_fields, setting

FORMAT_VERSION = 1
ROW_BYTES = 4  # a row's values are float32


@dataclass
class BufferConfig:
    """The ``buffer`` node of the training configuration.

    Attributes:
        capacity: transitions each member's FIFO ring holds (the paper: 500000; Table 2's RB^5000, RB^500).
    """

    capacity: int = setting(500_000, Integer(1, what="transitions per member"))

    def __post_init__(self):
        check_fields(self, "buffer.")


def row_width(obs_dim: int, act_dim: int) -> int:
    """Values in a row of the buffer: obs, action, reward, next_obs, terminated."""
    return 2 * obs_dim + act_dim + 2


def _zeros(shape: tuple, device: torch.device) -> torch.Tensor:
    """A float32 tensor of zeros. On the CPU, memory the OS maps zeroed on first use (NumPy's
    calloc), so a large ring costs nothing until it fills (``torch.zeros`` writes every byte:
    about 1 s for 20 members' 500k transitions) and the process holds only the rows written."""
    if device.type == "cpu":
        return torch.from_numpy(np.zeros(shape, dtype=np.float32))
    return torch.zeros(shape, device=device)


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, members: int = 1, device="cpu",
                 generator: torch.Generator | None = None):
        capacity = BufferConfig(capacity).capacity
        require(int(members) == members and members >= 1, "members", "an integer >= 1", members)
        self.capacity, self.obs_dim, self.act_dim, self.members = int(capacity), obs_dim, act_dim, int(members)
        self.device = torch.device(device)
        self.row = row_width(obs_dim, act_dim)
        self.data = _zeros((self.members, self.capacity, self.row), self.device)
        self.pos = np.zeros(self.members, dtype=np.int64)
        self.size = np.zeros(self.members, dtype=np.int64)
        self.generator = generator if generator is not None else torch.Generator(device=self.device)
        o, a = obs_dim, act_dim
        self._slices = {"obs": slice(0, o), "action": slice(o, o + a), "reward": o + a,
                        "next_obs": slice(o + a + 1, 2 * o + a + 1), "terminated": 2 * o + a + 1}
        self._members = torch.arange(self.members, device=self.device)

    def __len__(self) -> int:
        return int(self.size.min())

    def add(self, obs, action, reward, next_obs, terminated, mask=None) -> None:
        """Store one transition per member (arrays with leading axis E); only where ``mask``."""
        E = self.members
        row = np.concatenate([np.asarray(obs, np.float32).reshape(E, -1), np.asarray(action, np.float32).reshape(E, -1),
                              np.asarray(reward, np.float32).reshape(E, 1), np.asarray(next_obs, np.float32).reshape(E, -1),
                              np.asarray(terminated, np.float32).reshape(E, 1)], axis=1)
        require(row.shape[1] == self.row, "transition", f"obs of {self.obs_dim} and actions of {self.act_dim} values", row.shape)
        members = np.arange(E) if mask is None else np.flatnonzero(mask)
        if len(members) == 0:
            return
        rows = torch.from_numpy(row[members]).to(self.device)
        if len(members) == E:
            if np.all(self.pos == self.pos[0]):
                self.data[:, int(self.pos[0])] = rows
            else:
                self.data[self._members, torch.from_numpy(self.pos).to(self.device)] = rows
        else:
            m = torch.from_numpy(members).to(self.device)
            self.data[m, torch.from_numpy(self.pos[members]).to(self.device)] = rows
        self.pos[members] = (self.pos[members] + 1) % self.capacity
        self.size[members] = np.minimum(self.size[members] + 1, self.capacity)

    def sample(self, batch_size: int) -> dict:
        """A uniform batch per member: dict of tensors (E, B, ...) and (E, B) for reward/terminated."""
        require(self.size.min() > 0, "buffer", "at least one transition per member before sampling", self.size.tolist())
        u = torch.rand(self.members, batch_size, generator=self.generator, device=self.device)
        size = torch.as_tensor(self.size, device=self.device).unsqueeze(1)
        idx = (u * size).long().clamp_max_(size - 1)
        if self.members == 1:
            rows = self.data[0].index_select(0, idx[0]).unsqueeze(0)
        else:  # one gather over the flattened rings: row e * capacity + idx[e, b]
            flat = idx.add_(self._members.unsqueeze(1) * self.capacity).view(-1)
            rows = self.data.view(-1, self.row).index_select(0, flat).view(self.members, batch_size, self.row)
        return {k: rows[..., s] for k, s in self._slices.items()}

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the rings as they are (positions included), so that a reload samples identically."""
        n = int(self.size.max())
        data = self.data[:, :n].cpu().numpy()
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, format_version=FORMAT_VERSION, capacity=self.capacity, obs_dim=self.obs_dim,
                 act_dim=self.act_dim, size=self.size, pos=self.pos, data=data)
        os.replace(tmp, path)

    def load(self, path) -> None:
        """Replace the rings with those of a file written by :meth:`save`, after checking it all.

        A file that is not such an archive, of another format version or shape, or whose ``size``,
        ``pos`` or data are out of range (size > capacity or > the rows stored, pos outside
        [0, capacity) or not where the ring's next write goes, non-integer counters, NaN or infinite
        values, a ``terminated`` flag other than 0 or 1) is refused with a
        :class:`~aerorl.errors.FileFormatError` naming it; the buffer is then left as it was."""
        path = Path(path)
        header, size, pos, data = self._read(path)

        def refuse(problem):
            raise FileFormatError(path, problem)

        version = header["format_version"]
        if version != FORMAT_VERSION:
            refuse(f"replay buffer format version {version}, expected {FORMAT_VERSION}")
        for key, mine in (("capacity", self.capacity), ("obs_dim", self.obs_dim), ("act_dim", self.act_dim)):
            if header[key] != mine:
                refuse(f"buffer {key}={header[key]} does not match this buffer's {key}={mine}")
        for name, a in (("size", size), ("pos", pos)):
            if a.dtype.kind not in "iu":
                refuse(f"{name} holds {a.dtype} values, expected integers (transitions per member)")
        if size.shape != (self.members,) or pos.shape != (self.members,) or data.ndim != 3 \
                or data.shape[0] != self.members or data.shape[2] != self.row:
            refuse(f"buffer of size {size.shape}, pos {pos.shape} and data {data.shape} does not match "
                   f"{self.members} members with rows of {self.row} values")
        if data.dtype != np.float32:
            refuse(f"data holds {data.dtype} values, expected float32")
        stored = data.shape[1]
        if np.any(size < 0) or np.any(size > self.capacity):
            refuse(f"size {size.tolist()} outside [0, capacity={self.capacity}]")
        if np.any(size > stored) or stored > max(int(size.max(initial=0)), 0):
            refuse(f"size {size.tolist()} does not match the {stored} rows stored (the largest size)")
        if np.any(pos < 0) or np.any(pos >= self.capacity):
            refuse(f"pos {pos.tolist()} outside [0, capacity={self.capacity})")
        filling = size < self.capacity
        if np.any(pos[filling] != size[filling]):
            refuse(f"pos {pos.tolist()} is not the next write position of rings holding {size.tolist()} transitions")
        held = np.arange(stored)[None, :] < size[:, None]  # (E, stored): rows that hold a transition
        if not np.all(np.isfinite(data[held])):
            refuse("data holds NaN or infinite values")
        flag = data[..., self._slices["terminated"]][held]
        if not np.all((flag == 0.0) | (flag == 1.0)):
            refuse(f"terminated flags {np.unique(flag[(flag != 0.0) & (flag != 1.0)])[:5].tolist()} are not 0 or 1")
        written = int(self.size.max(initial=0))  # rows past the largest size were never written: still 0
        if written > stored:
            self.data[:, stored:written].zero_()
        self.data[:, :stored] = torch.from_numpy(data).to(self.device)
        self.size = size.astype(np.int64).copy()
        self.pos = pos.astype(np.int64).copy()

    @staticmethod
    def _read(path: Path):
        """(header {format_version, capacity, obs_dim, act_dim: int or None}, size, pos, data) of a buffer file."""
        if not path.is_file():
            raise FileFormatError(path, "no such file")
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = [k for k in ("capacity", "obs_dim", "act_dim", "size", "pos", "data") if k not in f.files]
                if missing:
                    raise FileFormatError(path, f"not a replay buffer file: lacks {missing}")
                header = {}
                for key in ("format_version", "capacity", "obs_dim", "act_dim"):
                    v = f[key] if key in f.files else None
                    if v is not None and (v.shape != () or v.dtype.kind not in "iu"):
                        raise FileFormatError(path, f"{key} is {v.dtype} {v.shape}, expected one integer")
                    header[key] = None if v is None else int(v)
                return header, f["size"], f["pos"], f["data"]
        except FileFormatError:
            raise
        except Exception as err:  # noqa: BLE001 - every failure of a received file becomes one clear error
            raise FileFormatError(path, f"not a readable NumPy archive ({type(err).__name__}: {err})") from None

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
