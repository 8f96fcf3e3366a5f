"""jaxphal against the independent NumPy/SciPy implementation (tests/reference.py)."""

import numpy as np
import pytest

from conftest import referenced, simulated

COM_TOL_MM = 0.01  # centre-of-mass agreement over the whole run [mm]
EXT_RTOL = 0.01  # extensions: max |error| / max |value| per MTU


@pytest.mark.parametrize("body", ["real", "virtual"])
def test_com_matches_reference(case, body):
    ours, ref = simulated(case), referenced(case)
    err_mm = np.abs(getattr(ours, f"{body}_com") - ref[f"{body}_com"]).max() * 1e3
    assert err_mm < COM_TOL_MM, f"{case} {body} COM differs by {err_mm:.3g} mm"


def test_tip_matches_reference(case):
    ours, ref = simulated(case), referenced(case)
    assert np.abs(ours.real_tip - ref["real_tip"]).max() * 1e3 < COM_TOL_MM


@pytest.mark.parametrize("name", ["q_se", "q_pe", "f_se", "f_pe", "eps"])
def test_extensions_and_forces_match_reference(case, name):
    ours, ref = getattr(simulated(case), name), referenced(case)[name]
    scale = np.abs(ref).max(axis=0)
    rel = (np.abs(ours - ref).max(axis=0) / scale).max()
    assert rel < EXT_RTOL, f"{case} {name}: relative error {rel:.3g}"


def test_rotation_matches_reference(case):
    """Orientation to the angle that moves the tip by the COM tolerance (0.01 mm / l)."""
    ours, ref = simulated(case), referenced(case)
    angle_tol = COM_TOL_MM * 1e-3 / 0.040
    for body in ("real", "virtual"):
        assert np.abs(getattr(ours, f"{body}_rot") - ref[f"{body}_rot"]).max() < angle_tol
