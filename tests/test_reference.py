"""jaxphal against the independent NumPy/SciPy implementation (tests/reference.py)."""

import numpy as np
import pytest

import reference
from conftest import config_path, referenced, simulated

COM_TOL_MM = 0.01  # centre-of-mass agreement over the whole run [mm]
EXT_RTOL = 0.01  # MTU extensions, forces, lengths: max |error| / swing per MTU
RATE_RTOL = 1e-4  # eps_dot: max |error| / fastest tendon-length change


@pytest.mark.parametrize("body", ["real", "virtual"])
def test_com_matches_reference(case, body):
    ours, ref = simulated(case), referenced(case)
    err_mm = np.abs(getattr(ours, f"{body}_com") - ref[f"{body}_com"]).max() * 1e3
    assert err_mm < COM_TOL_MM, f"{case} {body} COM differs by {err_mm:.3g} mm"


def test_tip_matches_reference(case):
    ours, ref = simulated(case), referenced(case)
    assert np.abs(ours.real_tip - ref["real_tip"]).max() * 1e3 < COM_TOL_MM


@pytest.mark.parametrize(
    "name",
    [
        "q_se",
        "q_pe",
        "f_se",
        "f_pe",
        "f_de",
        "f_cf",
        "eps",
        "tendon_length",
        "virtual_tendon_length",
    ],
)
def test_mtu_outputs_match_reference(case, name):
    """Per MTU, max |error| over the run against how far the value moves in it."""
    ours, ref = getattr(simulated(case), name), referenced(case)[name]
    swing = np.abs(ref - ref[0]).max(axis=0)
    rel = (np.abs(ours - ref).max(axis=0) / swing).max()
    assert rel < EXT_RTOL, f"{case} {name}: relative error {rel:.3g}"


def test_eps_dot_matches_reference(case):
    """The MTC error rate is a difference of two near-equal speeds (virtual and real
    shortening, ~1 mm/s against an eps_dot of ~1e-8 m/s), so it is compared on the
    scale of those speeds: the reference's fastest tendon-length change."""
    ours, ref = simulated(case), referenced(case)
    speed = np.abs(np.gradient(ref["tendon_length"], ref["t"], axis=0)).max()
    rel = np.abs(ours.eps_dot - ref["eps_dot"]).max() / speed
    assert rel < RATE_RTOL, f"{case} eps_dot: error {rel:.3g} of the tendon speed"


def test_rotation_matches_reference(case):
    """Orientation to the angle that moves the tip by the COM tolerance (0.01 mm / l)."""
    ours, ref = simulated(case), referenced(case)
    angle_tol = COM_TOL_MM * 1e-3 / 0.040
    for body in ("real", "virtual"):
        assert np.abs(getattr(ours, f"{body}_rot") - ref[f"{body}_rot"]).max() < angle_tol


def test_tension_only_rule_bites_and_matches_reference():
    """Muscles only pull. With a pre-tension of 0.1 mN the fast flexion's controller law
    K_P eps + R_D eps_dot + F_PT goes negative on a tenth of the run, where F_CF is
    clamped to 0 (and a tendon briefly goes slack, F_SE = 0): both implementations clamp
    on the same samples and agree on the forces through the kinks."""
    overrides = {"controller.pretension": 1e-4}
    ours = simulated("flexion_fast", **overrides)
    ref = reference.simulate(
        reference.load(config_path("flexion_fast"), overrides),
        rtol=1e-9,
        atol=1e-11,
        method="LSODA",
    )
    clamped = ours.f_cf == 0.0
    law = 300.0 * ours.eps + 5.0 * ours.eps_dot + 1e-4  # flexion_fast's K_P, R_D
    assert clamped.mean() > 0.05 and (law[clamped] < 0).all()
    assert (ours.q_se < 0).any() and (ours.f_se[ours.q_se < 0] == 0).all()
    assert np.array_equal(clamped, ref["f_cf"] == 0.0)
    for name in ("f_cf", "f_se", "eps"):
        swing = np.abs(ref[name] - ref[name][0]).max(axis=0)
        rel = (np.abs(getattr(ours, name) - ref[name]).max(axis=0) / swing).max()
        assert rel < EXT_RTOL, f"{name}: relative error {rel:.3g}"
    assert np.abs(ours.real_com - ref["real_com"]).max() * 1e3 < COM_TOL_MM


# flexion in the CI suite, adduction in the slow suite.
@pytest.mark.parametrize("case", ["flexion", pytest.param("adduction", marks=pytest.mark.slow)])
def test_kvaerno5_matches_reference(case):
    """The solver of differentiated solves (the shipped `auto` gives Rodas4 to the forward
    ones tested above), with the configs' chord stage solves, at the same tolerances."""
    ours, ref = simulated(case, **{"solver.name": "kvaerno5"}), referenced(case)
    for body in ("real", "virtual"):
        err_mm = np.abs(getattr(ours, f"{body}_com") - ref[f"{body}_com"]).max() * 1e3
        assert err_mm < COM_TOL_MM, f"{case} {body} COM differs by {err_mm:.3g} mm"
    for name in ("q_se", "q_pe", "f_se", "f_cf", "eps"):
        swing = np.abs(ref[name] - ref[name][0]).max(axis=0)
        rel = (np.abs(getattr(ours, name) - ref[name]).max(axis=0) / swing).max()
        assert rel < EXT_RTOL, f"{case} {name}: relative error {rel:.3g}"
