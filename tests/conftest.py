"""Shared fixtures: float64, strict warnings, cached simulations and reference runs."""

from __future__ import annotations

import functools
import os
import pathlib
import shutil
import tempfile

import diffrax as dfx
import jax
import numpy as np
import optimistix as optx
import pytest

import jaxphal as jp

jax.config.update("jax_enable_x64", True)
# Compiled programs go to a cache of this test session's own, never the user's: made by
# the xdist controller (or a lone process), shared by the workers, which inherit it.
# The process that made it removes it at the end.
_SESSION_CACHE = os.environ.get("JAXPHAL_TEST_SESSION_CACHE")
_OWN_CACHE = not _SESSION_CACHE or "PYTEST_XDIST_WORKER" not in os.environ
if _OWN_CACHE:
    _SESSION_CACHE = tempfile.mkdtemp(prefix="jaxphal-test-cache-")
    os.environ["JAXPHAL_TEST_SESSION_CACHE"] = _SESSION_CACHE
os.environ["JAXPHAL_CACHE_DIR"] = _SESSION_CACHE


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)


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


def integrator_errors(params, acts, methods, dt: float = 0.01):
    """The envs' fixed-step ROS2 (`jaxphal.plant.advance`, one (n_sub, n_jac) per entry of
    `methods`) against diffrax Kvaerno5 at rtol 1e-9 on the plant of the env params
    `params`, from its start state with the activations `acts` (steps, n) held per
    interval of `dt` [s]: the max tip error of each [mm], and how far the tip moved [mm]."""
    from jaxphal import plant as phys

    ph = params.physics
    f_cf = jax.numpy.asarray(acts) * params.f_max
    solver = dfx.Kvaerno5(root_finder=optx.Newton(1e-10, 1e-12))

    def advance_ros2(y, f, n_sub, n_jac):
        return phys.advance(y, f, ph, dt, n_sub, n_jac)

    def advance_kvaerno(y, f):
        sol = dfx.diffeqsolve(
            dfx.ODETerm(lambda t, x, a: phys.rates(x, a, ph)),
            solver,
            0.0,
            dt,
            1e-4,
            y,
            args=f,
            max_steps=4096,
            stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-12),
        )
        return jax.tree_util.tree_map(lambda x: x[-1], sol.ys)

    @functools.partial(jax.jit, static_argnums=0)
    def tips(advance):
        def body(y, f):
            y = advance(y, f)
            return y, phys.readout(y, ph).tip

        return jax.lax.scan(body, params.plant0, f_cf)[1]

    ref = np.asarray(tips(advance_kvaerno))
    errors = [
        np.abs(np.asarray(tips(functools.partial(advance_ros2, n_sub=n, n_jac=j))) - ref).max()
        for n, j in methods
    ]
    return [1e3 * e for e in errors], 1e3 * np.abs(ref - ref[0]).max()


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


# Files by their measured CI time, heaviest first: xdist hands the groups (files) out in
# collection order, and a heavy file handed out last runs alone on one worker while the
# other has finished.
_HEAVY_FIRST = (
    "test_gradients.py",
    "test_envs.py",
    "test_reference.py",
    "test_chain.py",
    "test_sweep.py",
    "test_cli.py",
    "test_transforms.py",
    "test_wheel.py",
    "test_rosenbrock.py",
    "test_invariants.py",
    "test_cache.py",
    "test_train.py",
    "test_paper.py",
)


# Files whose tests share `simulated(case)`: one xdist group, so one worker solves each
# case once (`--dist loadgroup`; every other file is a group of its own, as loadfile).
_SIMULATED = ("test_reference.py", "test_invariants.py", "test_paper.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("simulated" if name in _SIMULATED else name))
