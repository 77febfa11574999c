"""Loading ``torch.save`` files that may come from someone else, without running any of their code.

Every ``.pt`` file aerorl reads (``policy.pt``, a checkpoint's ``agent.pt`` and ``metrics.pt``, an
agent saved with ``save``) goes through :func:`load_tensors`: PyTorch's ``weights_only`` unpickler,
which rebuilds only tensors and plain containers (dict, list, tuple, str, int, float, bool, None)
and refuses every other object, so a file carrying a ``__reduce__`` payload is refused before
anything in it runs. Any failure (not a torch file, truncated, corrupted, a forbidden object) is
raised as a :class:`~aerorl.errors.FileFormatError` that names the file.
"""

from __future__ import annotations

from pathlib import Path

import torch

from aerorl.errors import FileFormatError


def load_tensors(path, map_location="cpu", expect: type = dict):
    """The tensors and plain containers of the ``torch.save`` file ``path``; nothing else is built."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, "no such file")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - every failure of an untrusted file becomes one clear error
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise FileFormatError(path, f"not a valid tensor file ({type(err).__name__}: {first[:300]})") from None
    if not isinstance(obj, expect):
        raise FileFormatError(path, f"holds a {type(obj).__name__}, expected a {expect.__name__}")
    return obj


def require_keys(obj: dict, keys, path) -> None:
    """Refuse the file ``path`` unless its dict ``obj`` holds every one of ``keys``."""
    missing = [k for k in keys if k not in obj]
    if missing:
        raise FileFormatError(path, f"lacks the entries {missing}")
