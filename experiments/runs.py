"""Finished runs as trials: where they are, which setting (preset) each ran, what it recorded.

Runs are found by their ``results.json`` anywhere under the given roots (a study root, a Hydra
multirun, an ensemble's ``member_XX/``, a single run). The setting (preset) of a run is recognised
from the settings it recorded (``results.json`` -> ``settings``, and ``env``), compared with those
of every preset of ``conf/experiment/``, so any directory layout works.

Every file of a run directory is read through :mod:`aerorl.run_format`, the one owner of the
format (file names, columns, the results.json reader, the win test); nothing here repeats it.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aerorl import run_format as rf
from aerorl.errors import FileFormatError
from experiments.paper import CONF_DIR

CFD_ENVS = ("cfd", "cfd_variable")  # the env names (conf/env/) that a CFD trial's results.json records
RETURN_THRESHOLD = 105.0  # Task 1, default reward: "reached the maximum return" (won returns ~109)
# columns of Trial.history (eval.csv, in aerorl.run_format.EVAL_COLUMNS order)
EPISODE, STEPS, EVAL_RETURN, EVAL_WON = (rf.EVAL_COLUMNS.index(c) for c in ("episode", "steps", "eval_return", "eval_won"))


# ============================================================================ presets
_SIGNATURES: dict | None = None
_EPISODES: dict = {}
_SETTING_KEYS = ("hidden_sizes", "batch_size", "buffer_capacity", "warmup_episodes", "c1", "c2", "dense_reward",
                 "density_ratio", "substeps", "action_noise", "target")


def _settings_of_cfg(cfg) -> dict:
    """The settings a trainer records (aerorl.trainer.key_settings), without the device."""
    from aerorl.trainer import key_settings

    return key_settings(cfg)


def preset_signatures() -> dict:
    """{preset: (env name, settings)} of every preset of conf/experiment/, composed with Hydra."""
    global _SIGNATURES
    if _SIGNATURES is None:
        from hydra import compose, initialize_config_dir
        from hydra.core.global_hydra import GlobalHydra

        from aerorl.config_schema import register_configs

        register_configs()  # the defaults that conf/ selects, the named CFD grids

        if GlobalHydra.instance().is_initialized():
            GlobalHydra.instance().clear()
        sigs = {}
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            for p in sorted(f.stem for f in (CONF_DIR / "experiment").glob("*.yaml")):
                cfg = compose("config", overrides=[f"+experiment={p}"])
                if cfg.env.get("physics_model", "low_order") == "cfd":
                    continue  # CFD runs are told apart by their env (identify_preset)
                sigs[p] = (str(cfg.env.name), _settings_of_cfg(cfg))
                _EPISODES[p] = int(cfg.episodes)
        _SIGNATURES = sigs
    return _SIGNATURES


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _differences(settings: dict, episodes, preset: str) -> list[str]:
    """'key=value' for each setting of a run (and its episodes) that differs from ``preset``'s."""
    s = preset_signatures()[preset][1]
    diff = [f"{k}={settings[k]}" for k in _SETTING_KEYS if k in settings and not _same(settings[k], s[k])]
    if episodes is not None and int(episodes) != preset_episodes(preset):
        diff.append(f"episodes={int(episodes)}")
    return diff


def identify_preset(res: dict, path: Path | str | None = None) -> str:
    """The preset whose settings a results.json records, all of them and its number of training
    episodes (``episodes``); CFD runs: 'cfd' / 'bvar_cfd' (500 episodes). A run that matches no
    preset is ``PRESET[key=value,...]``: its differences from the nearest preset (the one named by
    a directory of its path, as in the study layout ROOT/PRESET/AGENT/..., else the one with the
    fewest differences); such a row is tabulated without a paper comparison (tables.table_rows)."""
    env = str(res.get("env", "low_order"))
    episodes = res.get("episodes")
    if env.startswith("cfd"):
        name = "bvar_cfd" if (env == "cfd_variable" or res.get("settings", {}).get("target") == "variable") else "cfd"
        from experiments.paper import CFD_EPISODES

        return name if episodes is None or int(episodes) == CFD_EPISODES else f"{name}[episodes={int(episodes)}]"
    settings = res.get("settings", {})
    sigs = preset_signatures()

    def env_ok(p):
        return sigs[p][0] == env or "target" in settings

    diffs = {p: _differences(settings, episodes, p) for p in sigs if env_ok(p)}
    for p, d in diffs.items():
        if not d:
            return p
    named = [part for part in reversed(Path(path).parts) if part in diffs] if path is not None else []
    base = named[0] if named else min(diffs, key=lambda p: (len(diffs[p]), p != "baseline"))
    return f"{base}[{','.join(diffs[base])}]"


def preset_episodes(preset: str) -> int:
    """The training episodes of a preset (conf/experiment/PRESET.yaml, else the default of TrainConfig), as composed."""
    preset_signatures()
    return _EPISODES[preset]


def variant_of(name: str) -> tuple[str, str]:
    """('baseline', 'episodes=20') of a variant 'baseline[episodes=20]'; (name, '') of a preset."""
    if name.endswith("]") and "[" in name:
        base, _, rest = name.partition("[")
        return base, rest[:-1]
    return name, ""


@dataclass
class Trial:
    """One trained policy (one seed of a setting and agent)."""
    preset: str
    agent: str
    seed: int
    won: bool
    test_return: float
    tests: dict
    steps: int
    episodes: int
    wall_time: float
    dir: Path
    res: dict = field(repr=False)
    _history: np.ndarray | None = field(default=None, repr=False)
    _traj: dict | None = field(default=None, repr=False)

    def physics(self) -> str | None:
        """The solver and grid a CFD trial trained on, ``solver 2, grid c50`` (its job's provenance.json
        gives the solver's version, its results.json the named grid; "not recorded" where they do
        not say); None for a low-order trial."""
        if self.res.get("env") not in CFD_ENVS:
            return None
        prov = self.dir.parent / "provenance.json"
        version = None
        if prov.is_file():
            try:
                version = json.loads(prov.read_text()).get("solver_version")
            except (OSError, ValueError, AttributeError):
                version = None
        grid = (self.res.get("settings") or {}).get("cfd_grid")
        return (f"solver {version if version is not None else 'not recorded'}, "
                f"grid {grid if grid is not None else 'not recorded'}")

    @property
    def history(self) -> np.ndarray:
        """eval.csv as an array (episodes, 6), columns in ``aerorl.run_format.EVAL_COLUMNS`` order:
        episode, steps, train_return, train_length, eval_return, eval_won."""
        if self._history is None:
            p = self.dir / rf.EVAL
            self._history = rf.eval_rows(rf.read_eval(p)) if p.exists() else np.zeros((0, len(rf.EVAL_COLUMNS)))
        return self._history

    def trajectories(self) -> dict:
        """test_trajectory.csv (``aerorl.run_format.read_test_trajectories``): {set: [ {target, xy
        (n, 2), beta (n,), action (n-1,), states} per target ]}."""
        if self._traj is None:
            p = self.dir / rf.TEST_TRAJECTORY
            self._traj = rf.read_test_trajectories(p) if p.exists() else {}
        return self._traj

    def point_wins(self, test_set: str) -> np.ndarray | None:
        """Per target of a test set: reached or not (from results.json if recorded, else from the
        final state of each test trajectory, by the task's win test ``aerorl.run_format.reached``)."""
        t = self.tests.get(test_set)
        if t is None:
            return None
        for key in ("won_each", "wins", "won_per_target"):
            if isinstance(t.get(key), list):
                return np.asarray(t[key], dtype=bool)
        eps = self.trajectories().get(test_set)
        if not eps:
            return None
        task = dict(self.config().get("env", {}).get("task", {}))
        if "target" not in task and "target" in self.res.get("settings", {}):
            task["target"] = self.res["settings"]["target"]
        return np.asarray(rf.trajectory_wins(eps, task), dtype=bool)

    def config(self) -> dict:
        p = rf.config_path(self.dir)
        if p is None:
            return {}
        from omegaconf import OmegaConf

        return OmegaConf.to_container(OmegaConf.load(p), resolve=False)


def find_results(*roots) -> list[Path]:
    """Every results.json under the roots (recursively), sorted."""
    paths = []
    for r in roots:
        r = Path(r)
        if r.is_file() and r.name == rf.RESULTS:
            paths.append(r)
        elif r.is_dir():
            paths.extend(p for p in r.rglob(rf.RESULTS) if ".submitit" not in p.parts)
    return sorted(set(paths))


def collect(*roots) -> list[Trial]:
    """The trials under the roots, one per (preset, agent, seed) (duplicates: the first kept, warned)."""
    trials, seen = [], {}
    for p in find_results(*roots):
        try:
            res = rf.read_results(p)
        except FileFormatError as err:
            warnings.warn(f"skipping {p}: {err}", stacklevel=2)
            continue
        t = Trial(preset=identify_preset(res, p.parent), agent=str(res["agent"]), seed=int(res.get("member_seed", res.get("seed", 0))),
                  won=bool(res["won"]), test_return=float(res["test_return"]), tests=res.get("tests", {}),
                  steps=int(res.get("steps", 0)), episodes=int(res.get("episodes", 0)),
                  wall_time=float(res.get("wall_time", float("nan"))), dir=p.parent, res=res)
        key = (t.preset, t.agent, t.seed)
        if key in seen:
            warnings.warn(f"duplicate trial {key}: {p.parent} (keeping {seen[key]})", stacklevel=2)
            continue
        seen[key] = p.parent
        trials.append(t)
    return trials


def group(trials, preset=None, agent=None) -> list[Trial]:
    return sorted((t for t in trials if (preset is None or t.preset == preset) and (agent is None or t.agent == agent)),
                  key=lambda t: t.seed)


def steps_to(t: Trial, criterion: str = "won", threshold: float = RETURN_THRESHOLD) -> float:
    """Control steps (training samples) at the end of the first episode whose evaluation reached
    every evaluation target (criterion 'won') or a return >= threshold ('return'); nan if never."""
    h = t.history
    if not len(h):
        return float("nan")
    hit = h[:, EVAL_WON] >= 1.0 if criterion == "won" else h[:, EVAL_RETURN] >= threshold
    i = np.flatnonzero(hit)
    return float(h[i[0], STEPS]) if len(i) else float("nan")
