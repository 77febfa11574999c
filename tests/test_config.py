"""The configuration schema (aerorl.config_schema): one test per class of bad input (type, range,
empty, too large, unknown key), the schema against every key of conf/, and the CLI's answer to the
bad inputs of issue 21 (exit 2, the key named as typed, no traceback)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from aerorl.config_schema import buffer_bytes, clamp_warmup, unlisted, validate
from aerorl.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"


def error_of(cfg, **kw) -> str:
    with pytest.raises(ConfigError) as info:
        validate(cfg, **kw)
    return str(info.value)


@pytest.mark.parametrize("override, key", [
    ("seed=abc", "seed"), ("episodes=abc", "episodes"), ("members=abc", "members"),
    ("buffer.capacity=abc", "buffer.capacity"), ("agent.hidden_sizes=abc", "agent.hidden_sizes"),
    ("agent.actor_lr='0.001'", "agent.actor_lr"), ("progress=maybe", "progress"), ("env.task.target_xy=1", "env.task.target_xy"),
    ("agent.hidden_sizes=[32,abc]", "agent.hidden_sizes[1]"), ("env.task.max_steps=1.5", "env.task.max_steps"),
])
def test_wrong_type_names_the_key_and_what_is_allowed(compose_cfg, override, key):
    msg = error_of(compose_cfg(override))
    assert msg.startswith(key + "="), msg
    assert "is not allowed: " in msg


@pytest.mark.parametrize("overrides, key, allowed", [
    (["seed=-1"], "seed", "an integer in [0, 4294967295]"),
    (["seed=1e30"], "seed", "an integer in [0, 4294967295]"),
    (["members=0"], "members", "an integer >= 1"),
    (["agent.gamma=1"], "agent.gamma", "[0.0, 1.0)"),
    (["agent=td3", "agent.policy_delay=0"], "agent.policy_delay", "an integer >= 1"),
    (["env.task.won_tolerance=2"], "env.task.won_tolerance", "(0.0, 1.0)"),
    (["env.eval_set=eval5"], "env.eval_set", "one of fixed"),
    (["env.test_sets=[fixed,nowhere]"], "env.test_sets[1]", "one of fixed"),
    (["episodes=10", "warmup_episodes=11"], "warmup_episodes", "[0, episodes=10]"),
    (["buffer.capacity=10"], "agent.batch_size", "at most buffer.capacity=10"),
    (["env=cfd", "env.cfd.solver.nx=7"], "env.cfd.solver.nx", "a multiple of 4"),
    (["env=cfd", "env.cfd.solver.nx=16"], "env.cfd.solver.nx/env.cfd.solver.center_x", "contains the plate"),
    (["env=cfd", "env.cfd.port=70000"], "env.cfd.port", "an integer in [1, 65535]"),
    (["env.physics.chord=0.02"], "env.physics.chord", "equal to env.task.chord"),
])
def test_out_of_range_names_the_key_as_typed(compose_cfg, overrides, key, allowed):
    msg = error_of(compose_cfg(*overrides))
    assert msg.startswith(key + "="), msg
    assert allowed in msg


@pytest.mark.parametrize("override, key", [("env.test_sets=[]", "env.test_sets"), ("agent.hidden_sizes=[]", "agent.hidden_sizes"),
                                           ("env.name=''", "env.name")])
def test_empty_values_are_refused(compose_cfg, override, key):
    msg = error_of(compose_cfg(override))
    assert msg.startswith(key + "="), msg
    assert "non-empty" in msg


def test_too_large_buffer_is_refused_before_allocating(compose_cfg):
    msg = error_of(compose_cfg("buffer.capacity=1e12"))
    assert msg.startswith("buffer.capacity=1000000000000 is not allowed: the replay buffer would take"), msg
    assert "of memory is available" in msg
    # the arithmetic, against a given memory: 1000 transitions of one member fit in their bytes, not in one byte less
    need = buffer_bytes(1000, 2)
    assert need == 2 * 1000 * (2 * 6 + 1 + 2) * 4
    cfg = compose_cfg("buffer.capacity=1000", "members=2")
    validate(cfg, memory=need)
    assert "at most 999 transitions per member" in error_of(cfg, memory=need - 1)


@pytest.mark.parametrize("override, key", [("+foo=1", "foo"), ("+agent.foo=1", "agent.foo"), ("+env.task.foo=1", "env.task.foo"),
                                           ("+env.cfd.solver.foo=1", "env.cfd.solver.foo")])
def test_unknown_keys_are_refused(compose_cfg, override, key):
    extra = ["env=cfd"] if "cfd" in override else []
    msg = error_of(compose_cfg(*extra, override))
    assert msg.startswith(f"{key} is not a configuration key: the keys"), msg


def test_integers_written_as_floats_are_recorded_as_integers(compose_cfg):
    cfg = compose_cfg("seed=1e3", "buffer.capacity=5e3", "agent.hidden_sizes=[16.0,8]")
    validate(cfg)
    assert cfg.seed == 1000 and type(cfg.seed) is int
    assert type(cfg.buffer.capacity) is int and list(cfg.agent.hidden_sizes) == [16, 8]
    assert all(type(h) is int for h in cfg.agent.hidden_sizes)


def presets():
    return sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("agent", ["sac", "td3", "ddpg"])
@pytest.mark.parametrize("env", ["low_order", "low_order_variable", "cfd", "cfd_variable"])
def test_every_key_of_conf_is_in_the_schema_and_its_defaults_pass(compose_cfg, agent, env):
    cfg = compose_cfg(f"agent={agent}", f"env={env}")
    assert unlisted(OmegaConf.to_container(cfg, resolve=True)) == []
    validate(cfg)


@pytest.mark.parametrize("preset", presets())
def test_every_preset_passes_the_schema(compose_cfg, preset):
    # the transfer presets' mandatory init_from (its refusal without it: test_transfer.py)
    cfg = compose_cfg(f"+experiment={preset}", *(["init_from=/a/run"] if preset in ("transfer", "transfer_task2") else []))
    assert unlisted(OmegaConf.to_container(cfg, resolve=True)) == []
    validate(cfg)


def test_unlisted_finds_a_key_the_schema_lacks(compose_cfg):
    plain = OmegaConf.to_container(compose_cfg("env.task.ring_r_min=1.6"), resolve=True)
    assert unlisted(plain) == []  # listed
    plain["env"]["task"]["brand_new"] = 1
    plain["agent"]["members"] = 1  # a dataclass field that is not a key of the agent node
    assert sorted(unlisted(plain)) == ["agent.members", "env.task.brand_new"]


def test_a_dataclass_field_the_schema_does_not_list_is_checked_by_its_default(compose_cfg):
    # CfdParams.plate_angle_deg is listed; a field only the dataclass has is checked by its default's kind
    import dataclasses

    from aerorl.config_schema import Node, Number

    @dataclasses.dataclass
    class Params:
        listed: float = 1.0
        extra: int = 3

    node = Node({"listed": Number(0.0)}, fields=Params)
    assert node({"listed": 2.0, "extra": 4}, "x") == {"listed": 2.0, "extra": 4}
    with pytest.raises(ConfigError, match=r"^x\.extra='a' is not allowed: an integer"):
        node({"extra": "a"}, "x")


def test_short_run_lowers_warmup_with_a_note(compose_cfg):
    cfg = compose_cfg("episodes=5")
    note = clamp_warmup(cfg)
    assert cfg.warmup_episodes == 4
    assert "warmup_episodes=8" in note and "episodes=5" in note
    validate(cfg)
    cfg = compose_cfg("episodes=5", "warmup_episodes=5")  # explicit: left as given (5 random episodes is allowed)
    assert clamp_warmup(cfg, explicit=True) is None and cfg.warmup_episodes == 5
    cfg = compose_cfg("episodes=20")
    assert clamp_warmup(cfg) is None and cfg.warmup_episodes == 8


CLI_CASES = [
    (["seed=-1"], "seed"), (["seed=abc"], "seed"), (["episodes=abc"], "episodes"), (["members=abc"], "members"),
    (["buffer.capacity=abc"], "buffer.capacity"), (["agent.hidden_sizes=abc"], "agent.hidden_sizes"),
    (['agent.actor_lr="0.001"'], "agent.actor_lr"), (["buffer.capacity=1e12"], "buffer.capacity"),
    (["env.test_sets=[]"], "env.test_sets"), (["seed=1e30"], "seed"), (["env=cfd", "env.cfd.solver.nx=7"], "env.cfd.solver.nx"),
    (["episodes=4", "warmup_episodes=9"], "warmup_episodes"),
    (["env=cfd", "env.cfd.solver.kernel=hat"], "env.cfd.solver.kernel"),  # settings that left the solver
    (["env=cfd", "+env.cfd.solver.jump_correction=shear"], "env.cfd.solver.jump_correction"),
]

IN_PROCESS = """
import contextlib, io, json, sys
from aerorl.train import main
out = []
for args in json.loads(sys.argv[1]):
    sys.argv = ["aerorl.train", *args]
    err = io.StringIO()
    code = 0
    with contextlib.redirect_stderr(err):
        try:
            main()
        except SystemExit as e:
            code = e.code
    out.append([code, err.getvalue()])
print(json.dumps(out))
"""


def test_cli_bad_inputs_exit_2_naming_the_key(tmp_path):
    """The bad inputs of issue 21 through the CLI's entry point (Hydra's parsing included), in one
    interpreter; one of them also as a process of its own, from another directory."""
    # the arguments as a shell passes them: agent.actor_lr='"0.001"' arrives as agent.actor_lr="0.001"
    runs = [[*args, "progress=false", f"hydra.run.dir={tmp_path / str(i)}"]
            for i, (args, _) in enumerate(CLI_CASES)]
    p = subprocess.run([sys.executable, "-c", IN_PROCESS, json.dumps(runs)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    for (args, key), (code, err) in zip(CLI_CASES, json.loads(p.stdout.splitlines()[-1])):
        assert code == 2, (args, err)
        assert err.startswith(f"configuration error: {key}="), (args, err)
        assert "Traceback" not in err and "Error executing job" not in err, err
    assert not any((tmp_path / str(i) / "checkpoint").exists() for i in range(len(runs)))
    p = subprocess.run([sys.executable, "-m", "aerorl.train", "seed=abc", f"hydra.run.dir={tmp_path / 'own'}"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 2
    assert "configuration error: seed='abc' is not allowed: an integer in [0, 4294967295]; a string was given" in p.stderr
    assert "Traceback" not in p.stderr


# ---------------------------------------------------------------------------------------- resume=
def readme_line(start: str) -> str:
    """The README's command line that starts with ``start``, without its comment."""
    for line in (ROOT / "README.md").read_text().splitlines():
        if line.startswith(start):
            return line.split("#", 1)[0].strip()
    raise AssertionError(f"no README line starts with {start!r}")


def test_resume_recipe_of_the_readme_as_written(compose_cfg, train_signalled_at_tick, tmp_path):
    """A sweep's job, killed by SIGTERM, continues with the README's command pasted into a shell (only
    <date>/<time> filled in) to the numbers of an uninterrupted run; rerun, the finished run is skipped."""
    from aerorl.trainer import Trainer

    recipe = readme_line("python -m aerorl.train resume=multirun/<date>/<time>/")
    job = recipe.rsplit("/", 1)[1]  # agent=sac,episodes=10,seed=1
    overrides = job.split(",")
    sweep = tmp_path / "multirun" / "2025-01-31" / "10-00-00"
    p = train_signalled_at_tick(600, "os.kill(os.getpid(), signal.SIGTERM)",
                                ["-m", *overrides, "progress=false", f"hydra.sweep.dir={sweep}"])
    assert p.returncode == -15, p.stderr[-3000:]
    run = sweep / job
    assert (run / "checkpoint").is_dir() and not (run / "results.json").exists()
    command = recipe.replace("<date>/<time>", "2025-01-31/10-00-00")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run(["bash", "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"outputs in multirun/2025-01-31/10-00-00/{job}" in p.stdout
    resumed = json.loads((run / "results.json").read_text())
    ref = Trainer(compose_cfg(*overrides, "progress=false"), tmp_path / "ref").run()[0]
    assert (resumed["test_return"], resumed["steps"], resumed["won"]) == (ref["test_return"], ref["steps"], ref["won"])
    assert (run / "eval.csv").read_text() == (tmp_path / "ref" / "eval.csv").read_text()
    assert sorted(os.listdir(tmp_path)) == ["multirun", "ref"]  # the resume wrote into the run, nowhere else
    # again: finished, skipped; an override that would change the run is refused, naming the key
    p = subprocess.run(["bash", "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0 and f"{resumed['steps']} steps" in p.stdout
    p = subprocess.run(["bash", "-c", command + " seed=2"], cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 2 and p.stderr.startswith("configuration error: seed=2 is not allowed with resume="), p.stderr


def test_resume_of_a_directory_that_is_not_a_run(tmp_path):
    p = subprocess.run([sys.executable, "-m", "aerorl.train", f"resume={tmp_path}/nowhere,seed=1"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert p.returncode == 2
    assert p.stderr.startswith(f"configuration error: resume='{tmp_path}/nowhere,seed=1' is not allowed: a run directory"), p.stderr
    assert not (tmp_path / "nowhere,seed=1").exists() and not (tmp_path / "outputs").exists()


@pytest.mark.parametrize("entry", [["env=cfd"], ["env=cfd_variable"], ["+experiment=cfd"], ["+experiment=bvar_cfd"],
                                   ["+experiment=transfer", "init_from=x"]])
def test_every_cfd_entry_point_trains_on_the_training_grid(compose_cfg, entry):
    """env=cfd, env=cfd_variable and the CFD presets run on c50 (aerorl/cfd/grids.py: the uniform
    c/50 grid on the 6-level box, the validation's c50_L6); cfd_grid=c50_in200 puts the reference
    grid (the validation's c50_in200) in its place and changes the grid's keys only."""
    from aerorl.cfd.grids import GRID_KEYS, GRIDS, LOCAL, UNIFORM_L6, grid_name

    assert grid_name(UNIFORM_L6["c50_L6"]) == "c50" and grid_name(LOCAL["c50_in200"]) == "c50_in200"
    cfg = compose_cfg(*entry)
    validate(cfg)
    train = OmegaConf.to_container(cfg.env.cfd.solver)
    assert grid_name(train) == "c50" and {k: train[k] for k in GRIDS["c50"]} == GRIDS["c50"]
    ref = OmegaConf.to_container(compose_cfg(*entry, "cfd_grid=c50_in200").env.cfd.solver)
    assert grid_name(ref) == "c50_in200"
    assert sorted(k for k in ref if ref[k] != train[k]) == sorted(k for k in GRID_KEYS if GRIDS["c50"][k] != GRIDS["c50_in200"][k])
    tweaked = OmegaConf.to_container(compose_cfg(*entry, "env.cfd.solver.nx=240").env.cfd.solver)
    assert tweaked["nx"] == 240 and grid_name(tweaked) == "custom"  # a key of the command line overrides the grid's


def test_the_study_trains_the_cfd_row_on_the_training_grid(tmp_path, capsys):
    """What experiments.reproduce runs for Table 4's CFD row (--dry-run) composes to the c50 grid."""
    from aerorl.cfd.grids import grid_name
    from experiments import reproduce as R

    cmds = [c for c in R.plan(["table4"], tmp_path, cfd=True) if any(a.startswith("env=cfd") for a in c.argv)]
    assert cmds
    from tests.conftest import compose_config

    for c in cmds:
        over = [a for a in c.argv if "=" in a and not a.startswith(("hydra.", "-")) and "range(" not in a
                and not a.startswith(("seed=", "agent="))]
        cfg = compose_config(*over)
        assert grid_name(OmegaConf.to_container(cfg.env.cfd.solver)) == "c50", over


def test_each_named_grid_says_what_it_is_its_accuracy_and_cost():
    from aerorl.cfd.grids import describe

    assert describe("c50") == ("CFD grid c50 (training grid: c/50 finest, 200 x 128 x 6 levels): mean forces within "
                               "-7.8% (10 deg cL; 3-8% at most angles) of h -> 0, added mass +12.9%, about 20 ms of a core "
                               "per plate control step (20 plates batched)")
    assert describe("c50_in200").startswith("CFD grid c50_in200 (reference grid: c/200 finest, 288 x 144 x 8 levels): mean "
                                            "forces within 1.9% of h -> 0, added mass +3.6%, about 168 ms")
    assert "not a named grid" in describe("custom")


def test_an_unknown_cfd_grid_is_refused_with_the_known_names(compose_cfg):
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match="c50_in200"):
        compose_cfg("env=cfd", "cfd_grid=c/50")


def test_the_gymnasium_cfd_env_takes_a_named_grid(tmp_path, monkeypatch):
    """gymnasium.make's CFD ids train on c50 unless grid= names another; solver keys override it."""
    import gymnasium as gym

    from aerorl.cfd.grids import grid_name
    from aerorl.envs import cfd as cfd_env
    from aerorl.errors import ConfigError

    asked = []

    class Caught(Exception):
        pass

    def physics(solver, **kw):  # what the env would ask its server for
        asked.append(solver)
        raise Caught

    monkeypatch.setattr(cfd_env, "CfdClientPhysics", physics)
    for kw, name in (({}, "c50"), ({"grid": "c50_in200"}, "c50_in200"), ({"cfd": {"solver": {"nx": 240}}}, "custom")):
        with pytest.raises(Caught):
            gym.make("aerorl/GliderFixedTargetCFD-v0", **kw)
        assert grid_name(asked[-1]) == name, kw
    assert asked[-1]["nx"] == 240 and asked[-1]["cells_per_chord"] == 50

    with pytest.raises(ConfigError, match=r"grid='c100' is not allowed: a named CFD grid: one of \['c50', 'c50_in200'\]"):
        gym.make("aerorl/GliderFixedTargetCFD-v0", grid="c100")


def test_a_cfd_grid_with_a_low_order_env_is_refused_naming_the_key(compose_cfg):
    msg = error_of(compose_cfg("cfd_grid=c50"))
    assert msg.startswith("env.cfd is not a configuration key"), msg


# ---------------------------------------------------------------------------------------- retired keys
OLD_SOLVER = {"kernel": "roma3", "jump_correction": "none"}  # what runs wrote in env.cfd.solver up to commit 516c99b


def written_before(cfg, **solver) -> dict:
    """The plain configuration of ``cfg`` as the code before the retired settings left wrote it (config.yaml, a checkpoint)."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    plain["env"]["cfd"]["solver"].update(solver or OLD_SOLVER)
    return plain


def test_a_configuration_written_before_the_solver_settings_left_validates_and_compares_equal(compose_cfg):
    """A run folder's config.yaml or checkpoint that holds env.cfd.solver.kernel=roma3 and
    jump_correction=none (the defaults of the settings that left the solver) is valid, builds the
    same CFD parameters, and compares equal for a resume; validate drops the keys from it."""
    from aerorl.config_schema import with_defaults, without_retired
    from aerorl.envs.physics import Plate, cfd_settings
    from aerorl.envs.task import TaskConfig
    from aerorl.training.loop import resume_config

    cfg = compose_cfg("env=cfd")
    old = written_before(cfg)
    assert without_retired(old) == OmegaConf.to_container(cfg, resolve=True)
    assert resume_config(old) == resume_config(cfg) and with_defaults(old) == with_defaults(OmegaConf.to_container(cfg))
    old_cfg = OmegaConf.create(old)
    assert validate(old_cfg) == validate(cfg)
    assert "kernel" not in old_cfg.env.cfd.solver and "jump_correction" not in old_cfg.env.cfd.solver
    plate = Plate.of(TaskConfig(**old["env"]["task"]))
    assert cfd_settings(plate, old["env"]["cfd"]) == cfd_settings(plate, OmegaConf.to_container(cfg.env.cfd))
    assert without_retired(OmegaConf.to_container(cfg)) == OmegaConf.to_container(cfg)


@pytest.mark.parametrize("key, value", [("kernel", "hat"), ("jump_correction", "shear"), ("kernel", "peskin4")])
def test_a_configuration_with_a_retired_solver_setting_is_refused_naming_it(compose_cfg, key, value):
    from aerorl.envs.physics import Plate, cfd_settings
    from aerorl.envs.task import TaskConfig
    from aerorl.training.loop import resume_config

    old = written_before(compose_cfg("env=cfd"), **{key: value})
    said = f"env.cfd.solver.{key}='{value}' is not allowed: {key} was removed from the solver, which always runs"
    assert error_of(OmegaConf.create(old)).startswith(said)
    if value != "peskin4":
        assert error_of(OmegaConf.create(old)).endswith(f"; {key}='{value}' runs at commit 516c99b and before")
    with pytest.raises(ConfigError, match=f"^env.cfd.solver.{key}='{value}' is not allowed"):
        resume_config(old)
    with pytest.raises(ConfigError, match=f"^env.cfd.solver.{key}='{value}' is not allowed"):
        cfd_settings(Plate.of(TaskConfig(**old["env"]["task"])), old["env"]["cfd"])


def test_a_retired_solver_setting_on_the_command_line_is_ignored_at_its_default_with_a_note(capsys):
    """env.cfd.solver.kernel=roma3 (a job script or a resume command written before the setting left)
    is dropped with a note saying so; the composed configuration is the one without it."""
    from aerorl.config_schema import retired_overrides
    from aerorl.train import compose_config, without_retired_arguments

    args = ["env=cfd", "env.cfd.solver.kernel=roma3", "+env.cfd.solver.jump_correction='none'", "-m", "seed=1"]
    kept, notes = retired_overrides(args)
    assert kept == ["env=cfd", "-m", "seed=1"]
    assert notes == ["note: env.cfd.solver.kernel=roma3 is ignored: kernel was removed from the solver, which "
                     "always runs kernel='roma3' now; leave it out",
                     "note: +env.cfd.solver.jump_correction='none' is ignored: jump_correction was removed from the solver, "
                     "which always runs jump_correction='none' now; leave it out"]
    assert without_retired_arguments(args) == kept and capsys.readouterr().err == "\n".join(notes) + "\n"
    assert compose_config(["env=cfd", "env.cfd.solver.kernel=roma3"]) == compose_config(["env=cfd"])
    with pytest.raises(ConfigError, match="^env.cfd.solver.kernel='roma3,hat' is not allowed"):
        retired_overrides(["env.cfd.solver.kernel=roma3,hat"])
