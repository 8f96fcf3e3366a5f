"""The numba right-hand side (tests/reference_numba.py) against tests/reference.py."""

import numpy as np
import pytest

pytest.importorskip("numba", reason="numba not installed (pip install jaxphal[lsoda])")
pytest.importorskip("numbalsoda", reason="numbalsoda not installed (pip install jaxphal[lsoda])")

import reference  # noqa: E402
import reference_numba as rn  # noqa: E402
from conftest import CASES, config_path  # noqa: E402
from reference_numba import BODY  # noqa: E402

# Field groups of the state layout (tests/reference.py), offsets from the start of a chain
# or of the MTU block; each is compared on the scale of its own largest entry.
FINGER_CASES = ("finger", "finger_tap", "finger_circumduction")
CHAIN = {"p": (0, 3), "h": (3, 6), "R": (6, 15), "r_C": (15, 18), "theta": (18, 21)}


def rotation(axis, angle):
    """Rodrigues' rotation matrix."""
    k = np.asarray(axis) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def states(model, rng, count):
    """Off-equilibrium states of a magnitude the solves reach: every segment of both
    chains rotated and displaced, moving, joints and drive stretched, tendons slack
    (q_SE < 0) and taut."""
    n, straight = model.n, model.y0()
    for _ in range(count):
        y = straight.copy()
        for off in (model.off_virtual, model.off_real):
            for k, c in enumerate(model.c):
                o = off + BODY * k
                R = rotation(rng.normal(size=3), rng.uniform(0.1, 0.8))
                y[o : o + 3] = rng.normal(scale=1e-4, size=3)  # p [kg m/s]
                y[o + 3 : o + 6] = rng.normal(scale=1e-7, size=3)  # h [kg m^2/s]
                y[o + 6 : o + 15] = R.ravel()
                joint = straight[o + 15 : o + 18] - c  # O11 of the straight chain
                y[o + 15 : o + 18] = joint + R @ c + rng.normal(scale=1e-5, size=3)  # r_C [m]
                y[o + 18 : o + 21] = rng.normal(scale=0.1, size=3)  # theta [rad]
        o = model.off_mtu
        y[model.off_drive : o] = rng.normal(scale=1e-4, size=o - model.off_drive)  # q_d, q_r
        y[o : o + n] = rng.normal(scale=1e-5, size=n)  # q_SE [m], both signs
        y[o + n : o + 2 * n] = rng.uniform(0, 2e-3, size=n)  # q_PE [m]
        y[o + 2 * n : o + 3 * n] = rng.normal(scale=1e-5, size=n)  # p_dm [kg m/s]
        y[o + 3 * n : o + 4 * n] = rng.normal(scale=1e-4, size=n)  # eps [m]
        yield y


def groups(model):
    for off in (model.off_virtual, model.off_real):
        for k in range(model.N):
            for name, (a, b) in CHAIN.items():
                o = off + BODY * k
                yield f"{name} of segment {k} @ {off}", slice(o + a, o + b)
    yield "drive", slice(model.off_drive, model.off_mtu)
    for j, name in enumerate(("q_SE", "q_PE", "p_dm", "eps")):
        yield name, slice(model.off_mtu + j * model.n, model.off_mtu + (j + 1) * model.n)


@pytest.mark.parametrize(
    "case, size", [(case, 61) for case in CASES] + [(f, 159) for f in FINGER_CASES]
)
def test_rhs_matches_reference(case, size):
    """Equal to tests/reference.py's `Model.rhs` to 1e-12 of each field's scale, before,
    during and after the commanded motion (with gravity and a base off the origin, which
    the shipped cases leave at zero): the phalange's three cases (tip drive) and the
    finger's three (joint drive, three segments, tendons over several joints)."""
    P = reference.load(
        config_path(case), {"sim.gravity": [0.3, -9.81, 1.2], "phalange.base": [1e-3, -2e-3, 3e-3]}
    )
    model, p = reference.Model(P), rn.pack(P)
    assert rn.size(p) == model.size == size
    np.testing.assert_array_equal(rn.y0(p), model.y0())
    rng = np.random.default_rng(23)
    for y in states(model, rng, 4):
        for t in (0.0, P.t0 + 0.3 * P.rise, P.t0 + P.rise + 0.5 * P.dwell, P.t0 + 13.7, 55.0):
            ours, ref = rn.rhs(t, y, p), model.rhs(t, y)
            for name, s in groups(model):
                scale = np.max(np.abs(ref[s]))
                assert scale > 0, (name, t)
                err = np.max(np.abs(ours[s] - ref[s]))
                assert err <= 1e-12 * scale, (name, t, err, scale)


@pytest.mark.parametrize(
    "case, overrides, tol",
    [
        (  # the full rest-to-rest flexion, squeezed into 2 s
            "flexion",
            {
                "trajectory.t_start": 0.25,
                "trajectory.rise": 0.5,
                "trajectory.dwell": 0.25,
                "trajectory.fall": 0.5,
                "sim.t_end": 2.0,
            },
            1e-9,
        ),
        (  # a restart at t_start, where the commanded velocity jumps
            "circumduction",
            {"trajectory.t_start": 0.25, "trajectory.rpm": 30.0, "sim.t_end": 0.6},
            1e-8,
        ),
    ],
)
def test_lsoda_matches_reference(case, overrides, tol):
    """numbalsoda's solve follows the SciPy reference (Radau) to ~1e-9 m on the real COM
    (a motion of millimetres) at the same tight tolerances, and counts its rhs calls."""
    P = reference.load(config_path(case), overrides)
    ref = reference.simulate(P, rtol=tol, atol=tol * 1e-3, method="Radau")
    Y, nfev = rn.simulate(rn.pack(P), tol, tol * 1e-3, ref["t"])
    com = ref["real_com"][:, 0]
    assert np.ptp(com, axis=0).max() > 3e-3  # it moves [m]
    np.testing.assert_allclose(Y[:, rn.real_com(rn.pack(P))[0]], com, rtol=0, atol=2e-9)
    assert nfev > len(ref["t"])
