"""Shared fixtures: float64, strict warnings, cached simulations and reference runs."""

from __future__ import annotations

import functools
import os
import pathlib
import tempfile

import jax
import numpy as np
import pytest

import jaxphal as jp

jax.config.update("jax_enable_x64", True)
# Compiled programs go to a cache of this session's own, never the user's.
os.environ["JAXPHAL_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxphal-test-cache-")

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
CASES = ("flexion", "adduction", "circumduction")
# What `jaxphal simulate` writes into figures/, in order (README).
FIGURE_FILES = [
    "desired_angle.png",
    "postures.png",
    "com.png",
    "mtc_se.png",
    "pe.png",
    "energy.png",
    "animation.gif",
]


def config_path(case: str) -> pathlib.Path:
    return CONFIGS / f"{case}.toml"


@functools.cache
def simulated(case: str, **overrides):
    """jaxphal trajectory of a shipped case (NumPy leaves), cached per session."""
    traj = jp.simulate(jp.load_config(config_path(case), overrides or None))
    return jax.tree_util.tree_map(np.asarray, traj)


@functools.cache
def referenced(case: str):
    """The independent NumPy/SciPy reference of a shipped case, cached per session."""
    from reference import load, simulate

    return simulate(load(config_path(case)), rtol=1e-9, atol=1e-11, method="LSODA")


@pytest.fixture(params=CASES)
def case(request):
    return request.param


def one_line_error(err: str, must_contain: str) -> None:
    """`err` is one line, `jaxphal: error: ...`, holding `must_contain`, no traceback."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxphal: error: ")
    assert must_contain in lines[0], lines[0]
    assert "Traceback" not in err


@pytest.fixture
def no_compile(monkeypatch):
    """Fail the test if anything reaches the sweep's compile step."""
    from jaxphal import _sweep

    def refuse(*args, **kwargs):
        raise AssertionError("compiled before the grid was checked")

    monkeypatch.setattr(_sweep, "_compiled", refuse)
