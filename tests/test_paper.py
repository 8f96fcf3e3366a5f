"""The paper's qualitative results (docs/model.md Sec. 9) as assertions on the shipped cases."""

import numpy as np
import pytest

from conftest import simulated


def _at(traj, t):
    return int(np.searchsorted(traj.t, t - 1e-9))


# Largest real-vs-virtual COM gap allowed [mm]: the stiff flexion and adduction gains
# (K_P = 6.7e3 N/m) hold the real COM within a micrometre of the virtual one over a
# 10 mm excursion; circumduction's soft K_P = 50 N/m lets it lag by a few hundredths.
TRACK_TOL_MM = {"flexion": 1e-3, "adduction": 1e-3, "circumduction": 0.1}


def test_real_com_tracks_virtual_com(case):
    """Figs. 8, 14, 19: the real COM follows the virtual COM."""
    tr = simulated(case)
    err = np.linalg.norm(tr.real_com - tr.virtual_com, axis=-1)
    excursion = np.linalg.norm(tr.virtual_com - tr.virtual_com[0], axis=-1).max()
    assert excursion > 5e-3  # the phalange really moves (> 5 mm)
    assert err.max() * 1e3 < TRACK_TOL_MM[case], f"{case}: gap {err.max() * 1e3:.3g} mm"


def test_se_settles_fast_pe_in_about_6_s(case):
    """Figs. 9-10: SE reaches its pre-tension equilibrium at once, PE in roughly 6 s."""
    tr = simulated(case)
    i10 = _at(tr, 10.0)

    def settle_time(q, tol=0.05):
        dev = np.abs(q[: i10 + 1] - q[i10]).max(axis=1) / np.abs(q[i10]).max()
        late = np.nonzero(dev > tol)[0]
        return tr.t[late[-1] + 1]

    assert settle_time(tr.q_se) <= 0.2
    assert 4.0 <= settle_time(tr.q_pe) <= 8.0


def test_mtu_forces_track_mtc_forces(case):
    """Figs. 9a/c, 9d/f: F_SE at the insertion follows F_CF (after the first second)."""
    tr = simulated(case)
    late = tr.t > 1.0
    err = np.abs(tr.f_se[late] - tr.f_cf[late]).max(axis=0) / tr.f_cf[late].max(axis=0)
    assert err.max() < 1e-3


@pytest.mark.parametrize(
    "case, relaxed, extended",
    [("flexion", [0, 1], [2, 3]), ("adduction", [0, 2], [1, 3])],
)
def test_relax_extend_patterns_and_reversal(case, relaxed, extended):
    """Flexion: MTUs 1, 2 relax and 3, 4 extend; adduction: 1, 3 relax and 2, 4 extend;
    the patterns reverse on the return motion."""
    tr = simulated(case)
    i10, i20, i40, i50 = (_at(tr, t) for t in (10, 20, 40, 50))
    out = tr.q_se[i20] - tr.q_se[i10]
    back = tr.q_se[i50] - tr.q_se[i40]
    assert (out[relaxed] < 0).all() and (out[extended] > 0).all()
    assert (back[relaxed] > 0).all() and (back[extended] < 0).all()
    # PE: the extended pair stretches more than the relaxed pair, and gives it back.
    gap = lambda i: tr.q_pe[i, extended].mean() - tr.q_pe[i, relaxed].mean()  # noqa: E731
    assert gap(i20) - gap(i10) > 1e-4  # > 0.1 mm
    assert gap(i50) - gap(i40) < -1e-4


@pytest.mark.parametrize("case", ["flexion", "adduction"])
def test_no_change_during_dwell(case):
    """Dwell 20-40 s: extensions stay put (after the flexion transient has passed)."""
    tr = simulated(case)
    i10, i20, i25, i40 = (_at(tr, t) for t in (10, 20, 25, 40))
    for q in (tr.q_se, tr.q_pe):
        change = np.abs(q[i20] - q[i10])
        drift = np.ptp(q[i25:i40], axis=0)
        assert (drift < 0.02 * change).all()


def test_circumduction_pairs_move_together():
    """Circumduction: the ulnar pair (1, 3) moves together against the radial pair (2, 4)
    as the tip circles through -Z0 and +Z0."""
    tr = simulated("circumduction")
    on = tr.t > 12.0
    tip_z = tr.real_tip[on, 2]
    for name, min_corr in (("tendon_length", 0.99), ("q_se", 0.7)):
        q = getattr(tr, name)[on]
        ulnar_minus_radial = q[:, 0] + q[:, 2] - q[:, 1] - q[:, 3]
        assert np.corrcoef(ulnar_minus_radial, tip_z)[0, 1] > min_corr, name
