"""The package as a user installs it: a wheel in a fresh virtual environment, run from an
unrelated directory (no checkout on the path), with the cache of compiled solves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STEP_BOTH_IDS = """
import gymnasium as gym
import jaxphal
assert set(jaxphal.GYM_IDS) <= set(gym.registry)
for env_id in ("jaxphal/PhalangeTrack-v0", "jaxphal/PhalangeReach-v0"):  # finger envs: slow suite
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    obs, reward, term, trunc, info = env.step(env.action_space.sample())
    assert obs.shape == env.observation_space.shape and not term, (env_id, info)
print(jaxphal.__file__)
"""


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    """A fresh venv holding the built wheel; its dependencies come from this environment
    through a .pth line (which does not run this environment's editable-install hooks)."""
    tmp = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=600,
    )
    wheel = next(tmp.glob("jaxphal-*.whl"))
    env = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True)
    python = env / "bin" / "python"
    purelib = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(purelib, "_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "-q",
            str(wheel),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return wheel, env, Path(purelib)


def test_wheel_installs_one_top_level_package(venv):
    wheel, _, purelib = venv
    with zipfile.ZipFile(wheel) as z:
        tops = {name.split("/")[0] for name in z.namelist()}
        names = set(z.namelist())
    assert {t for t in tops if not t.endswith(".dist-info")} == {"jaxphal"}
    for case in ("flexion", "adduction", "circumduction", "flexion_fast"):
        assert f"jaxphal/configs/{case}.toml" in names
    assert {"jaxphal/envs/_gym.py", "jaxphal/train/ppo.py"} <= names
    assert not (purelib / "envs").exists() and not (purelib / "train").exists()


def test_wheel_runs_the_main_job_and_both_envs_from_anywhere(venv, tmp_path):
    _, env, purelib = venv
    run_env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "EQX_ON_ERROR")}
    run_env["JAXPHAL_CACHE_DIR"] = str(tmp_path / "cache")
    cmd = [
        env / "bin" / "jaxphal",
        "simulate",
        "flexion",
        "--set",
        "sim.t_end=1",
        "--out",
        "out",
        "-q",
    ]
    sources = []
    for _ in range(2):  # first run compiles; the repeat loads the solve from the cache
        done = subprocess.run(
            cmd, cwd=tmp_path, env=run_env, capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["status"] == "ok"
        sources.append(summary["timings"]["source"])
    assert sources == ["compiled", "disk"]
    assert (tmp_path / "out" / "figures" / "animation.gif").stat().st_size > 10_000
    done = subprocess.run(
        [env / "bin" / "python", "-c", STEP_BOTH_IDS],
        cwd=tmp_path,
        env=run_env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith(str(purelib)), done.stdout  # the wheel, not the checkout
