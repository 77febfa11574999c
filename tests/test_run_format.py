"""The run-directory format: one module writes and reads every file, without torch."""

import json
import subprocess
import sys

import numpy as np
import pytest

from aerorl import run_format as rf
from aerorl.errors import FileFormatError


def test_the_module_imports_no_torch():
    code = "import sys, aerorl.run_format; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_eval_csv_round_trip_as_named_columns(tmp_path):
    rows = [[0, 115, 78.5, 115, 80.02147831995404, 0.0], [1, 230, 80.8, 115, 109.5, 1.0]]
    rf.write_eval(tmp_path / rf.EVAL, rows)
    assert (tmp_path / rf.EVAL).read_text().splitlines()[0] == ",".join(rf.EVAL_COLUMNS)
    cols = rf.read_eval(tmp_path / rf.EVAL)
    assert list(cols) == list(rf.EVAL_COLUMNS)
    np.testing.assert_array_equal(cols["steps"], [115, 230])
    assert cols["eval_return"][0] == 80.02147831995404  # written exactly
    np.testing.assert_array_equal(rf.eval_rows(cols), rows)
    rf.write_eval(tmp_path / "empty.csv", [])
    assert rf.eval_rows(rf.read_eval(tmp_path / "empty.csv")).shape == (0, 6)


@pytest.mark.parametrize("text,problem", [("a,b\n1,2\n", "header"), (",".join(rf.EVAL_COLUMNS) + "\n1,2,x,4,5,6\n", "numbers"),
                                          (",".join(rf.EVAL_COLUMNS) + "\n1,2,3\n", "numbers"), ("", "header")])
def test_a_bad_eval_csv_is_refused_naming_it(tmp_path, text, problem):
    (tmp_path / rf.EVAL).write_text(text)
    with pytest.raises(FileFormatError, match=problem) as err:
        rf.read_eval(tmp_path / rf.EVAL)
    assert err.value.path == str(tmp_path / rf.EVAL)


def test_results_record_reader(tmp_path):
    record = {k: 0 for k in rf.RESULTS_KEYS}
    rf.write_results(tmp_path / rf.RESULTS, record)
    assert rf.read_results(tmp_path / rf.RESULTS) == record
    (tmp_path / "bad.json").write_text(json.dumps({"won": True}))
    with pytest.raises(FileFormatError, match="lacks"):
        rf.read_results(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(FileFormatError, match="run record"):
        rf.read_results(tmp_path / "bad.json")
    assert rf.without_provenance({**record, "wall_time": 3.0}) == rf.without_provenance({**record, "wall_time": 9.0})
    assert "wall_time" in rf.PROVENANCE_FIELDS and "test_return" not in rf.PROVENANCE_FIELDS


def test_trajectory_round_trip_and_the_win_test(tmp_path):
    b = np.array([[-0.02, 0.002]])
    near = [0.0, 0.0, -10.0, 0.0, 0.0], [-0.02 + 1e-5, 0.002, -9.0, 0.0, 0.1]
    far = [0.0, 0.0, -10.0, 0.0, 0.0], [-0.02 + 1e-3, 0.002, -9.0, 0.0, 0.1]
    tests = {"fixed": {"targets": b, "won": np.zeros((2, 1), bool), "paths": [list(near), list(far)],
                       "actions": [[0.5], [-0.5]]}}
    for e in range(2):
        rf.write_test_trajectories(tmp_path / f"{e}.csv", tests, e)
    (ep0,), (ep1,) = (rf.read_test_trajectories(tmp_path / f"{e}.csv")["fixed"] for e in range(2))
    np.testing.assert_array_equal(ep0["target"], b[0])
    np.testing.assert_array_equal(ep0["states"], near)
    np.testing.assert_array_equal(ep1["action"], [-0.5])
    # rho / rho0 <= won_tolerance with rho0 = |AB| (Task 1): 1e-5 m of 0.02 m is within 1 %, 1e-3 is not
    assert rf.trajectory_wins([ep0, ep1]).tolist() == [True, False]
    # Task 2's rho0 is the ring's outer radius (2.1 chords): 1e-3 m is within 5 % of it
    assert rf.trajectory_wins([ep1], {"target": "variable", "won_tolerance": 0.05}).tolist() == [True]
    (tmp_path / "bad.csv").write_text(",".join(rf.TRAJECTORY_COLUMNS) + "\nfixed,0,1\n")
    with pytest.raises(FileFormatError, match="line 2"):
        rf.read_test_trajectories(tmp_path / "bad.csv")


def test_member_directories():
    assert rf.member_dir("/r", 0, 1).as_posix() == "/r"
    assert rf.member_dir("/r", 3, 20).as_posix() == "/r/member_03"


def test_policy_and_networks_files_round_trip_and_refuse_what_is_not_theirs(tmp_path):
    import torch

    actor = {"0.weight": torch.arange(6.0).view(2, 3), "0.bias": torch.zeros(2)}
    rf.write_policy(tmp_path / rf.POLICY, actor, "td3", "best", 41)
    got = rf.read_policy(tmp_path / rf.POLICY)
    assert (got["algo"], got["policy"], got["episode"]) == ("td3", "best", 41)
    assert all(torch.equal(got["actor"][k], v) for k, v in actor.items())
    networks = {"actor": actor, "critic": {"w": torch.ones(3)}}
    rf.write_networks(tmp_path / rf.NETWORKS, "sac", 500, networks)
    assert torch.equal(rf.read_networks(tmp_path / rf.NETWORKS, "sac")["critic"]["w"], torch.ones(3))
    with pytest.raises(FileFormatError, match=r"networks\.pt.*holds 'sac' networks; this run trains 'td3'"):
        rf.read_networks(tmp_path / rf.NETWORKS, "td3")
    with pytest.raises(FileFormatError, match=r"policy\.pt: lacks the entries \['format', 'networks'\]"):  # not a networks file
        rf.read_networks(tmp_path / rf.POLICY, "td3")
    rf.write_policy(tmp_path / "nan.pt", {"w": torch.tensor([float("nan")])}, "td3", "final", 0)
    with pytest.raises(FileFormatError, match=r"nan\.pt.*NaN or infinite"):
        rf.read_policy(tmp_path / "nan.pt")
    rf.write_policy(tmp_path / "odd.pt", [1, 2], "td3", "final", 0)
    with pytest.raises(FileFormatError, match=r"odd\.pt.*not a dict of tensors"):
        rf.read_policy(tmp_path / "odd.pt")
