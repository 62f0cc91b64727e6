"""The wheel works outside the checkout: built with ``pip wheel``, installed with ``--no-deps``
into a temporary folder, and run from another temporary folder on a copied thesis problem (the
platform file comes from the package data, not from the checkout)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"      # a copy: setuptools builds in the source folder
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "out", "build", "*.egg-info",
                                                              "__pycache__", ".pytest_cache"))
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"), str(src)]
    try:   # the test extras install both, so the wheel builds without a network
        import setuptools  # noqa: F401
        import wheel as _wheel  # noqa: F401
        build.insert(4, "--no-build-isolation")
    except ImportError:
        pass
    subprocess.run(build, check=True, capture_output=True, text=True, cwd=tmp)
    (wheel,) = (tmp / "dist").glob("tiltmpc-*.whl")
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, text=True)
    work = tmp / "work"
    work.mkdir()
    shutil.copy(ROOT / "problems" / "thesis" / "exp1_benchmark.toml", work / "exp1.toml")
    env = {**os.environ, "PYTHONPATH": str(site)}
    return work, site, env


def _tiltmpc(args, work, env):
    return subprocess.run([sys.executable, "-m", "tiltmpc.cli", *args], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)


def test_the_installed_wheel_is_the_one_that_runs(installed):
    work, site, env = installed
    out = subprocess.run([sys.executable, "-c", "import tiltmpc, tiltmpc_drivers; print(tiltmpc.__file__); "
                          "print(tiltmpc_drivers.__file__)"], cwd=work, env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert all(Path(p).is_relative_to(site) for p in out), out
    assert (site / "tiltmpc" / "data" / "platforms" / "thesis_6upu.toml").is_file()


def test_solve_nlp_and_platform_work_from_the_wheel(installed):
    work, _, env = installed
    r = _tiltmpc(["solve", "exp1.toml", "--method", "nlp", "--out", "res", "--no-plot", "--quiet"], work, env)
    assert r.returncode == 0, r.stderr
    summary = json.loads((work / "res" / "summary.json").read_text())
    assert summary["status"] == "optimal" and summary["platform"] == "thesis_6upu"
    assert (work / "res" / "setpoints.csv").is_file()
    r = _tiltmpc(["platform"], work, env)
    assert r.returncode == 0, r.stderr
    assert "thesis_6upu" in r.stdout
