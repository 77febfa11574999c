"""Loading ``torch.save`` files that may come from someone else, without running any of their code.

Every ``.pt`` file aerorl reads (``policy.pt``, ``networks.pt``, a checkpoint's ``agent.pt`` and
``metrics.pt``, an agent saved with ``save``) goes through :func:`load_tensors`: PyTorch's
``weights_only`` unpickler, which rebuilds only tensors and plain containers (dict, list, tuple, str,
int, float, bool, None) and refuses every other object, so a file carrying a ``__reduce__`` payload
is refused before anything in it runs. Before torch reads it, the file must be a regular file in
torch's zip layout whose members are stored uncompressed (what ``torch.save`` writes), so that
what it holds is no larger than the file; after, its containers may hold at most
:data:`MAX_NODES` values, nested at most :data:`MAX_NESTING` deep. Any failure (not a torch file,
truncated, corrupted, a forbidden object, a digest that differs) is raised as a
:class:`~aerorl.errors.FileFormatError` that names the file.

:func:`save_tensors` (``policy.pt``, ``networks.pt``) writes the sha256 of the file into its zip
comment (``aerorl-sha256:<hex>``, over every byte before the comment's length); :func:`load_tensors`
checks it where present, so a changed byte anywhere in such a file is refused. A file without a
comment (an older aerorl wrote it, or ``torch.save``) loads as before, unchecked.
"""

from __future__ import annotations

import hashlib
import io
import os
import stat
import zipfile
from pathlib import Path

import torch

from aerorl.errors import FileFormatError

MAX_NODES = 1_000_000  # values in a file's containers (shared ones counted each time they are reached)
MAX_NESTING = 100  # levels of containers
MAX_MEMBERS = 100_000  # members of its zip archive


def _read(path: Path) -> bytes:
    """The bytes of the regular file ``path`` (a FIFO, device or folder is refused without waiting on it)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err.strerror or err})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise FileFormatError(path, "not a regular file (a folder, FIFO or device is never read)")
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read()
    except OSError as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err})") from None
    finally:
        os.close(fd)


def _check_archive(data: bytes, path: Path) -> None:
    """Refuse bytes that are not torch's uncompressed zip layout, or whose digest differs (before
    torch allocates anything)."""
    stored, actual = _digest_of(data, path)
    if stored is not None and stored != actual:
        raise FileFormatError(path, "its sha256 differs from the digest written with it: the file is corrupted or was altered")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            infos = z.infolist()
            if len(infos) > MAX_MEMBERS:
                raise FileFormatError(path, f"not a valid tensor file: its archive has {len(infos)} members, more than {MAX_MEMBERS}")
            packed = [i.filename for i in infos if i.compress_type != zipfile.ZIP_STORED or i.compress_size != i.file_size
                      or i.flag_bits & 0x1]
            if packed:
                raise FileFormatError(path, f"not a valid tensor file: its member {packed[0]!r} is compressed or encrypted "
                                            "(torch.save stores members as they are; a compressed one can unpack to far more "
                                            "than the file)")
            total = sum(i.file_size for i in infos)
            if total > len(data):
                raise FileFormatError(path, f"not a valid tensor file: its members claim {total} bytes, more than the "
                                            f"file's {len(data)}")
            bad = z.testzip()
    except FileFormatError:
        raise
    except Exception as err:  # noqa: BLE001 - zipfile's many ways of finding a corrupted archive
        raise FileFormatError(path, f"not a valid tensor file (not the zip layout that torch.save writes: "
                                    f"{type(err).__name__}: {str(err)[:200]})") from None
    if bad is not None:
        raise FileFormatError(path, f"not a valid tensor file: its member {bad!r} fails its CRC check (the file is corrupted)")


def _torch_problem(err: Exception) -> str:
    """What torch found wrong, without its advice to load the file unprotected."""
    text = str(err).strip()
    if "Weights only load failed" in text:
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        why = next((ln for ln in lines if "weights_only" not in ln and "Weights only load failed" not in ln
                    and not ln.startswith("Check the documentation")), "an object of a type it may not build")
        return (f"it holds objects other than tensors and plain containers ({why[:300]}); aerorl never builds "
                "such objects from a file, as they can run code")
    lines = [ln for ln in text.splitlines() if ln.strip() and "weights_only" not in ln]
    first = lines[0].strip() if lines else type(err).__name__
    return f"{type(err).__name__}: {first[:300]}"


def _walk(obj, path: Path) -> None:
    """Refuse containers beyond MAX_NODES values or MAX_NESTING levels (counted without recursion)."""
    count, stack = 0, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        count += 1
        if count > MAX_NODES:
            raise FileFormatError(path, f"not a valid tensor file: its containers hold more than {MAX_NODES} values")
        if isinstance(o, (dict, list, tuple)):
            if d > MAX_NESTING:
                raise FileFormatError(path, f"not a valid tensor file: its containers nest deeper than {MAX_NESTING} levels")
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))


COMMENT = b"aerorl-sha256:"  # the zip comment of a file written by save_tensors: then its digest
_EOCD = b"PK\x05\x06"  # the zip archive's end record: ... 2 bytes of comment length, the comment


def _digest_of(data: bytes, path: Path) -> tuple[str | None, str]:
    """(the digest in the zip comment or None, the sha256 of the bytes it covers: all before the
    comment's length). A comment that is not one of save_tensors' is refused."""
    end = data.rfind(_EOCD, max(0, len(data) - 22 - 65535))
    if end < 0 or len(data) < end + 22:
        raise FileFormatError(path, "not a valid tensor file (no zip end record)")
    length = int.from_bytes(data[end + 20:end + 22], "little")
    comment = data[end + 22:]
    if length != len(comment):
        raise FileFormatError(path, f"not a valid tensor file: its zip comment is {len(comment)} bytes where its end "
                                    f"record says {length} (the file is corrupted)")
    if not comment:
        return None, ""
    hexdigest = comment[len(COMMENT):]
    if not comment.startswith(COMMENT) or len(hexdigest) != 64 or not all(c in b"0123456789abcdef" for c in hexdigest):
        raise FileFormatError(path, f"its zip comment is not the sha256 digest that aerorl writes ({comment[:80]!r}): "
                                    "the file is corrupted or was altered")
    return hexdigest.decode(), hashlib.sha256(memoryview(data)[:end + 20]).hexdigest()


def save_tensors(obj: dict, path) -> None:
    """``torch.save`` the dict ``obj`` to ``path`` with the sha256 of the file in its zip comment
    (:data:`COMMENT`; checked by :func:`load_tensors`). Written beside ``path`` and then renamed:
    never half a file."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getvalue()
    end = data.rfind(_EOCD)
    if end < 0 or data[end + 20:] != b"\x00\x00":  # pragma: no cover - torch.save writes no comment
        raise RuntimeError("torch.save wrote an unexpected zip end record")
    comment = COMMENT + hashlib.sha256(data[:end + 20]).hexdigest().encode()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data[:end + 20] + len(comment).to_bytes(2, "little") + comment)
    os.replace(tmp, path)


def load_tensors(path, map_location="cpu", expect: type = dict):
    """The tensors and plain containers of the ``torch.save`` file ``path``; nothing else is built."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "no such file")
    data = _read(path)
    _check_archive(data, path)
    try:
        obj = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - every failure of an untrusted file becomes one clear error
        raise FileFormatError(path, f"not a valid tensor file ({_torch_problem(err)})") from None
    if not isinstance(obj, expect):
        raise FileFormatError(path, f"holds a {type(obj).__name__}, expected a {expect.__name__}")
    _walk(obj, path)
    return obj


def require_keys(obj: dict, keys, path) -> None:
    """Refuse the file ``path`` unless its dict ``obj`` holds every one of ``keys``."""
    missing = [k for k in keys if k not in obj]
    if missing:
        raise FileFormatError(path, f"lacks the entries {missing}")
