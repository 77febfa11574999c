"""Member 0's training episodes, step by step (``record_training=true``): the paper's Figures 8b and 9."""

from __future__ import annotations

import numpy as np

from aerorl import run_format as rf
from aerorl.errors import FileFormatError


class TrainingRecorder:
    """Every training episode of one member, step by step (``record_training=true``): what the
    paper's Figures 8b and 9 draw. Rows: the plate state (x, y, u, v, beta) before each control
    step with the normalised action then taken (before noise), and the final state (action NaN)."""

    COLUMNS = rf.TRAINING_PATH_COLUMNS

    def __init__(self):
        self.episodes, self.targets, self.rows = [], [], []

    def step(self, state, action: float) -> None:
        self.rows.append([*state, action])

    def end(self, state, target) -> None:
        self.step(state, float("nan"))
        self.episodes.append(np.array(self.rows, dtype=np.float32))
        self.targets.append(np.asarray(target, dtype=np.float64).copy())
        self.rows = []

    def arrays(self) -> dict:
        """``paths`` (rows, 6) of every ended episode, ``lengths`` (rows per episode), ``targets``
        (episodes, 2), ``current``: the rows of the episode in progress."""
        w = len(self.COLUMNS)
        return {"paths": np.concatenate(self.episodes) if self.episodes else np.zeros((0, w), np.float32),
                "lengths": np.array([len(p) for p in self.episodes], dtype=np.int64),
                "targets": np.array(self.targets, dtype=np.float64).reshape(-1, 2),
                "current": np.array(self.rows, dtype=np.float32).reshape(-1, w), "columns": np.array(self.COLUMNS)}

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays())

    def load(self, path) -> None:
        try:
            with np.load(path, allow_pickle=False) as f:
                self.load_state_dict({k: f[k] for k in ("paths", "lengths", "targets", "current")}, path)
        except (OSError, KeyError, ValueError, EOFError) as err:
            if isinstance(err, FileFormatError):
                raise
            raise FileFormatError(path, f"not a training-paths archive ({type(err).__name__}: {err})") from None

    def state_dict(self) -> dict:
        a = self.arrays()
        a.pop("columns")
        return a

    def load_state_dict(self, state: dict, path=None) -> None:
        """The recorded episodes of ``state``; FileFormatError naming ``path`` (a checkpoint's part,
        path None: ValueError, which the checkpoint's reader names its directory in) if they do not fit."""
        paths, lengths, targets, current = (np.asarray(state[k]) for k in ("paths", "lengths", "targets", "current"))
        w = len(self.COLUMNS)
        ok = (paths.ndim == 2 and paths.shape[1] == w and current.ndim == 2 and current.shape[1] == w
              and lengths.ndim == 1 and np.issubdtype(lengths.dtype, np.integer) and np.all(lengths >= 1)
              and int(lengths.sum()) == len(paths) and targets.shape == (len(lengths), 2))
        if not ok:
            why = (f"recorded paths of {paths.shape} rows, lengths summing to {int(lengths.sum())}, targets "
                   f"{targets.shape}: expected rows of {w} values, one target per episode")
            raise ValueError(why) if path is None else FileFormatError(path, why)
        self.episodes = np.split(paths, np.cumsum(lengths)[:-1]) if len(lengths) else []
        self.targets = list(targets)
        self.rows = [list(r) for r in current]


def load_training_paths(path) -> tuple[list, np.ndarray]:
    """A ``training_paths.npz``: (one array (rows, 6) per training episode, targets (episodes, 2))."""
    rec = TrainingRecorder()
    rec.load(path)
    return rec.episodes, np.array(rec.targets).reshape(-1, 2)
