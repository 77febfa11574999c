"""A plain (non-editable) install works: the wheel built from this checkout, installed in a fresh
virtualenv that reuses the dependencies (torch, gymnasium, hydra, ...) of the environment running
the tests, runs from another directory: ``python -m aerorl``, ``aerorl-train`` (10 episodes),
``aerorl-evaluate``, Hydra's tab completion.

That environment is a virtualenv or the system's install, whichever runs pytest: the new
virtualenv is given its site-packages (``outer_site_dirs``) through a .pth file, not through
``--system-site-packages``, which would give it the system's packages only (a virtualenv's
dependencies would then be missing).

About a minute; deselect with ``-m "not install"``."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.install

SOURCES = ("pyproject.toml", "setup.py", "README.md", "aerorl", "conf")


def run(cmd, cwd, timeout=300, **env):
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    p = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                       env={**clean, "OMP_NUM_THREADS": "1", **env})
    assert p.returncode == 0, f"{cmd}: exit {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def outer_site_dirs() -> list[str]:
    """The site-packages directories of the interpreter running the tests, in its order: a
    virtualenv's (with the system's after them where it was made with --system-site-packages), or
    the system's; the user site where it is enabled."""
    import site
    import sysconfig

    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    dirs += [sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]]
    out: list[str] = []
    for d in dirs:
        if d not in out and Path(d).is_dir():
            out.append(d)
    return out


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """bin/ of a virtualenv where the wheel of this checkout is installed (not editable)."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"  # a copy: the build writes build/ and *.egg-info beside the sources
    src.mkdir()
    for name in SOURCES:
        s = ROOT / name
        if s.is_dir():
            shutil.copytree(s, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(s, src / name)
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", tmp / "dist", src], tmp)
    wheels = list((tmp / "dist").glob("aerorl-*.whl"))
    assert len(wheels) == 1
    run([sys.executable, "-m", "venv", tmp / "venv"], tmp)
    bin_dir = tmp / "venv" / "bin"
    # the outer environment's site-packages after the new one's: site.addsitedir also runs their .pth
    # files, as for the system's site-packages of a --system-site-packages virtualenv
    purelib = run([bin_dir / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp).stdout.strip()
    lines = [f"import site; site.addsitedir({d!r})" for d in outer_site_dirs()]
    (Path(purelib) / "_outer_site_packages.pth").write_text("\n".join(lines) + "\n")
    # --no-index: nothing is downloaded; the dependencies (torch, hydra, ...) are the reused site-packages'
    run([bin_dir / "python", "-m", "pip", "install", "-q", "--no-index", "--force-reinstall", "--no-deps", wheels[0]], tmp)
    work = tmp / "elsewhere"
    work.mkdir()
    return bin_dir, work


def test_installed_package_is_the_wheel_not_the_checkout(venv):
    bin_dir, work = venv
    p = run([bin_dir / "python", "-c", "import aerorl, aerorl.train as t; print(aerorl.__file__); print(t.CONF_DIR)"], work)
    pkg, conf = p.stdout.split()
    assert Path(pkg).is_relative_to(bin_dir.parent) and Path(conf) == Path(pkg).parent / "conf"
    assert sorted(f.name for f in (Path(conf) / "env").glob("*.yaml")) == sorted(f.name for f in (ROOT / "conf" / "env").glob("*.yaml"))
    shipped = sorted(f.name for f in (Path(pkg).parent / "cfd" / "flows").glob("*.npz"))  # the training grid's initial flow
    assert shipped == sorted(f.name for f in (ROOT / "aerorl" / "cfd" / "flows").glob("*.npz")) and shipped
    p = run([bin_dir / "python", "-m", "aerorl"], work)
    for word in ("aerorl-train", "aerorl-evaluate", "aerorl-cfd-server", "aerorl/GliderFixedTarget-v0", conf):
        assert word in p.stdout
    assert "usage" in run([bin_dir / "aerorl-cfd-server", "--help"], work).stdout


def test_train_and_evaluate_from_another_directory(venv):
    bin_dir, work = venv
    p = run([bin_dir / "aerorl-train", "episodes=10", "progress=false", "hydra.run.dir=run10"], work)
    assert f"outputs in {work / 'run10'}" in p.stdout and "10 episodes" in p.stdout
    res = json.loads((work / "run10" / "results.json").read_text())
    assert res["episodes"] == 10
    assert (work / "run10" / "policy.pt").is_file()
    p = subprocess.run([str(bin_dir / "aerorl-evaluate"), "run10"], cwd=work, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"})
    assert p.returncode in (0, 1), p.stderr  # 1: the 10-episode policy lost its test
    assert "Traceback" not in p.stderr
    p = run([bin_dir / "python", "-m", "aerorl.train", "--help"], work)
    assert "agent: ddpg, sac, td3" in p.stdout


def test_hydra_tab_completion_of_the_console_script(venv):
    bin_dir, work = venv
    script = run([bin_dir / "aerorl-train", "-sc", "install=bash"], work).stdout
    assert script.rstrip().endswith("complete -o nospace -o default -F hydra_bash_completion aerorl-train")
    p = run([bin_dir / "aerorl-train", "-sc", "query=bash"], work, COMP_LINE="aerorl-train agent=", COMP_POINT="19")
    assert set(p.stdout.split()) >= {"agent=ddpg", "agent=sac", "agent=td3"}
    p = run([bin_dir / "aerorl-train", "-sc", "query=bash"], work, COMP_LINE="aerorl-train env=cfd env.cfd.solver.n")
    assert {"env.cfd.solver.nx=", "env.cfd.solver.ny="} <= set(p.stdout.split())
