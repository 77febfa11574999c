"""The FIFO replay buffer with a member axis (paper Section 4.2: first-in-first-out replacement)."""

import numpy as np
import pytest
import torch

from aerorl.buffers import ReplayBuffer
from aerorl.errors import ConfigError

OBS, ACT = 3, 1


def transition(value, E=1):
    """One transition per member whose every field encodes ``value`` (member e adds 100 e)."""
    v = np.array([value + 100.0 * e for e in range(E)])
    return (np.repeat(v[:, None], OBS, 1), v[:, None] / 1000.0, v, np.repeat(v[:, None], OBS, 1) + 0.5,
            (v % 2 == 1).astype(np.float32))


def stored(buf, tmp_path, name="b.npz"):
    path = tmp_path / name
    buf.save(path)
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def test_fifo_overwrite_keeps_last_in_order(tmp_path):
    buf = ReplayBuffer(5, OBS, ACT, generator=torch.Generator().manual_seed(0))
    for i in range(8):
        buf.add(*transition(i))
    assert len(buf) == 5
    f = stored(buf, tmp_path)
    assert int(f["pos"][0]) == 8 % 5  # the next write overwrites the oldest, at the ring position
    ring = np.roll(f["data"][0], -int(f["pos"][0]), axis=0)  # oldest first
    np.testing.assert_array_equal(ring[:, OBS + ACT], [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(ring[:, :OBS], np.repeat(np.arange(3, 8.0)[:, None], OBS, 1))
    # sampling only ever returns the 5 held transitions
    got = set(buf.sample(2000)["reward"].flatten().tolist())
    assert got == {3.0, 4.0, 5.0, 6.0, 7.0}


def test_fields_are_split_correctly():
    buf = ReplayBuffer(4, OBS, ACT)
    buf.add(*transition(7))
    b = buf.sample(3)
    assert torch.all(b["obs"] == 7) and torch.all(b["next_obs"] == 7.5)
    assert torch.allclose(b["action"], torch.tensor(0.007)) and torch.all(b["reward"] == 7)
    assert torch.all(b["terminated"] == 1.0)


def test_sampling_is_uniform():
    n, draws = 10, 20000
    buf = ReplayBuffer(n, OBS, ACT, generator=torch.Generator().manual_seed(1))
    for i in range(n):
        buf.add(*transition(i))
    r = buf.sample(draws)["reward"].flatten().numpy().astype(int)
    counts = np.bincount(r, minlength=n)
    assert counts.sum() == draws and np.all(counts > 0)
    expected = draws / n
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < 33.7  # 9 degrees of freedom, p = 1e-4


def test_sampling_uniform_over_partially_filled_ring():
    buf = ReplayBuffer(100, OBS, ACT, generator=torch.Generator().manual_seed(2))
    for i in range(3):
        buf.add(*transition(i))
    r = buf.sample(3000)["reward"].flatten().numpy().astype(int)
    counts = np.bincount(r, minlength=3)
    assert len(counts) == 3 and np.all(np.abs(counts - 1000) < 150)  # never an empty slot (value 0 thrice)


def test_shapes_for_members():
    E, B = 3, 7
    buf = ReplayBuffer(10, OBS, ACT, members=E)
    for i in range(4):
        buf.add(*transition(i, E))
    b = buf.sample(B)
    assert b["obs"].shape == (E, B, OBS) and b["next_obs"].shape == (E, B, OBS)
    assert b["action"].shape == (E, B, ACT)
    assert b["reward"].shape == (E, B) and b["terminated"].shape == (E, B)
    # member e only sees its own transitions (values 100 e + i)
    for e in range(E):
        vals = b["reward"][e]
        assert torch.all((vals >= 100 * e) & (vals < 100 * e + 4))


def test_per_member_mask(tmp_path):
    E = 3
    buf = ReplayBuffer(4, OBS, ACT, members=E)
    buf.add(*transition(1, E), mask=np.array([True, False, True]))
    assert buf.size.tolist() == [1, 0, 1]
    assert len(buf) == 0
    with pytest.raises(ConfigError):
        buf.sample(2)
    buf.add(*transition(2, E))
    buf.add(*transition(3, E), mask=[False, True, False])
    assert buf.size.tolist() == [2, 2, 2]
    d = stored(buf, tmp_path)["data"][:, :, OBS + ACT]
    np.testing.assert_array_equal(d, [[1, 2], [102, 103], [201, 202]])
    buf.add(*transition(4, E), mask=[False, False, False])
    assert buf.size.tolist() == [2, 2, 2]


def test_save_load_round_trip_after_wrap(tmp_path):
    E = 2
    buf = ReplayBuffer(5, OBS, ACT, members=E)
    for i in range(7):
        buf.add(*transition(i, E))
    buf.add(*transition(50, E), mask=[True, False])  # members now at different ring positions
    a = stored(buf, tmp_path, "a.npz")
    other = ReplayBuffer(5, OBS, ACT, members=E)
    other.load(tmp_path / "a.npz")
    assert other.size.tolist() == buf.size.tolist()
    b = stored(other, tmp_path, "b.npz")
    np.testing.assert_array_equal(a["data"], b["data"])
    oldest_first = [np.roll(a["data"][e, :, OBS + ACT], -int(a["pos"][e])) for e in range(E)]
    np.testing.assert_array_equal(oldest_first, [[3, 4, 5, 6, 50], [102, 103, 104, 105, 106]])
    # the loaded buffer continues exactly like the original: the next add overwrites the oldest
    for x in (buf, other):
        x.add(*transition(60, E))
    c, d = stored(buf, tmp_path, "c.npz"), stored(other, tmp_path, "d.npz")
    np.testing.assert_array_equal(c["data"], d["data"])
    np.testing.assert_array_equal([np.roll(c["data"][e, :, OBS + ACT], -int(c["pos"][e])) for e in range(E)],
                                  [[4, 5, 6, 50, 60], [103, 104, 105, 106, 160]])


def test_save_load_round_trip_partial(tmp_path):
    buf = ReplayBuffer(10, OBS, ACT, members=2)
    for i in range(3):
        buf.add(*transition(i, 2))
    buf.save(tmp_path / "p.npz")
    other = ReplayBuffer(10, OBS, ACT, members=2)
    other.load(tmp_path / "p.npz")
    assert other.size.tolist() == [3, 3]
    torch.testing.assert_close(other.data, buf.data, rtol=0, atol=0)


def test_load_into_a_fuller_buffer_leaves_the_file_s_rings_alone(tmp_path):
    """Rows the buffer held past the file's are cleared: the same rings as a fresh buffer's."""
    small = ReplayBuffer(10, OBS, ACT, members=2)
    small.add(*transition(7, 2))
    small.save(tmp_path / "s.npz")
    used = ReplayBuffer(10, OBS, ACT, members=2)
    for i in range(6):
        used.add(*transition(i, 2), mask=[True, i < 4])
    used.load(tmp_path / "s.npz")
    fresh = ReplayBuffer(10, OBS, ACT, members=2)
    fresh.load(tmp_path / "s.npz")
    torch.testing.assert_close(used.data, fresh.data, rtol=0, atol=0)
    assert used.size.tolist() == [1, 1] and used.pos.tolist() == [1, 1]
    assert not used.data[:, 1:].any() and used.data[:, 0].any()


def test_file_is_plain_npz(tmp_path):
    buf = ReplayBuffer(4, OBS, ACT, members=2)
    buf.add(*transition(1, 2))
    buf.save(tmp_path / "x.npz")
    with np.load(tmp_path / "x.npz", allow_pickle=False) as f:
        assert {"format_version", "capacity", "obs_dim", "act_dim", "size", "data"} <= set(f.files)
        assert int(f["capacity"]) == 4 and int(f["obs_dim"]) == OBS and int(f["act_dim"]) == ACT
        assert f["data"].dtype == np.float32 and f["data"].shape == (2, 1, 2 * OBS + ACT + 2)
    assert not list(tmp_path.glob("*.tmp*"))  # the temporary file was moved into place


def test_resume_after_wrap_samples_identically(tmp_path):
    buf = ReplayBuffer(5, OBS, ACT, generator=torch.Generator().manual_seed(0))
    for i in range(8):
        buf.add(*transition(i))
    buf.save(tmp_path / "r.npz")
    gen_state = buf.state_dict()
    other = ReplayBuffer(5, OBS, ACT)
    other.load(tmp_path / "r.npz")
    other.load_state_dict(gen_state)
    torch.testing.assert_close(buf.sample(16)["reward"], other.sample(16)["reward"], rtol=0, atol=0)


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}
    d.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del d[k]
    np.savez(dst, **d)


def test_version_mismatch_raises(tmp_path):
    buf = ReplayBuffer(4, OBS, ACT)
    buf.add(*transition(1))
    buf.save(tmp_path / "v.npz")
    _rewrite(tmp_path / "v.npz", tmp_path / "v2.npz", format_version=np.array(99))
    with pytest.raises(ValueError, match="version"):
        ReplayBuffer(4, OBS, ACT).load(tmp_path / "v2.npz")
    _rewrite(tmp_path / "v.npz", tmp_path / "v3.npz", format_version=None)
    with pytest.raises(ValueError, match="version"):
        ReplayBuffer(4, OBS, ACT).load(tmp_path / "v3.npz")


@pytest.mark.parametrize("kwargs,key", [
    (dict(capacity=5, obs_dim=OBS, act_dim=ACT, members=2), "capacity"),
    (dict(capacity=4, obs_dim=OBS + 1, act_dim=ACT, members=2), "obs_dim"),
    (dict(capacity=4, obs_dim=OBS, act_dim=2, members=2), "act_dim"),
    (dict(capacity=4, obs_dim=OBS, act_dim=ACT, members=3), "members"),
    (dict(capacity=4, obs_dim=OBS, act_dim=ACT, members=1), "members"),
])
def test_shape_mismatch_raises(tmp_path, kwargs, key):
    buf = ReplayBuffer(4, OBS, ACT, members=2)
    buf.add(*transition(1, 2))
    buf.save(tmp_path / "s.npz")
    other = ReplayBuffer(**kwargs)
    with pytest.raises(ValueError, match=key):
        other.load(tmp_path / "s.npz")
    assert other.size.sum() == 0  # untouched


@pytest.mark.parametrize("cap", [0, -1, 2.5])
def test_bad_capacity(cap):
    with pytest.raises(ConfigError, match="capacity"):
        ReplayBuffer(cap, OBS, ACT)


def test_bad_members_and_transition():
    with pytest.raises(ConfigError, match="members"):
        ReplayBuffer(4, OBS, ACT, members=0)
    buf = ReplayBuffer(4, OBS, ACT)
    with pytest.raises(ConfigError, match="transition"):
        buf.add(np.zeros((1, OBS + 1)), np.zeros((1, ACT)), [0.0], np.zeros((1, OBS)), [0.0])
    with pytest.raises(ConfigError):
        buf.sample(1)  # empty


def test_sampling_reproducible_with_generator_state():
    buf = ReplayBuffer(20, OBS, ACT, members=2, generator=torch.Generator().manual_seed(3))
    for i in range(20):
        buf.add(*transition(i, 2))
    state = buf.state_dict()
    a = buf.sample(8)
    buf.load_state_dict(state)
    b = buf.sample(8)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
