"""The right-hand side of tests/reference.py in numba, integrated by numbalsoda's LSODA.

What a researcher who needs no gradients could write instead of jaxphal: the one-segment
phalange with its tip drive (kinds flexion, adduction, circumduction; MTU paths of any
number of points on the ground or the segment), in the state layout of tests/reference.py
(61 entries for four MTUs), as an `@njit` function `rhs(t, y, p)` of a flat float64
parameter array `p` (`pack`), and a numba `cfunc` of `numbalsoda.lsoda_sig` for
`numbalsoda.lsoda` (its finite-difference Jacobian; it counts its calls in `p[NFEV]`).
Needs numba and numbalsoda (the `lsoda` extra); `jaxphal bench --only lsoda` times it.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numbalsoda import lsoda, lsoda_sig

KINDS = ("flexion", "adduction", "circumduction")
BODY = 21  # state entries per chain
OFF_DRIVE = 2 * BODY  # q_d (3), then q_SE, q_PE, p_dm, eps (n each)
REAL_COM = slice(BODY + 15, BODY + 18)  # the real chain's centre of mass in y [m]

# Slots of the packed parameter array (SI units): scalars, 3-vectors from BASE, and from
# HEADER the MTUs: K_P (n), R_D (n), path point counts (n), then per path point
# (segment, x, y, z); NFEV counts the cfunc's calls, LENGTH is the array's length.
NFEV, LENGTH, L, RAD, MASS, KD, RDRIVE, FPT, KSE, RDE, PE_A, PE_B, L0, DM = range(14)
KIND, AMP, T0, RISE, DWELL, FALL, RC, RPM, REACH, N_MTU = range(14, 24)
BASE, KT, RT, KR, RR, G = range(24, 42, 3)
HEADER = 42


def pack(P) -> np.ndarray:
    """Flat float64 parameters of a one-segment tip-kind `reference.RefParams`."""
    if P.N != 1 or P.kind not in KINDS:
        raise ValueError(f"one segment and a tip kind {KINDS} only, got {P.N}, {P.kind!r}")
    head = np.zeros(HEADER)
    scalars = {
        L: P.l[0],
        RAD: P.r[0],
        MASS: P.m[0],
        KD: P.kd,
        RDRIVE: P.rdrive,
        FPT: P.fpt,
        KSE: P.kse,
        RDE: P.rde,
        PE_A: P.a,
        PE_B: P.b,
        L0: P.L0,
        DM: P.dm,
        KIND: KINDS.index(P.kind),
        AMP: P.amp,
        T0: P.t0,
        RISE: P.rise,
        DWELL: P.dwell,
        FALL: P.fall,
        RC: P.rc,
        RPM: P.rpm,
        N_MTU: P.n,
        REACH: np.linalg.norm([0.0, P.l[0], 0.0]),  # reference.tip_reach for N = 1
    }
    for slot, value in scalars.items():
        head[slot] = value
    for slot, v in (
        (BASE, P.base),
        (KT, P.kt[0]),
        (RT, P.rt[0]),
        (KR, P.kr[0]),
        (RR, P.rr[0]),
        (G, P.g),
    ):
        head[slot : slot + 3] = v
    points = [np.column_stack([segs, pts]).ravel() for pts, segs in P.paths]
    counts = [len(segs) for _, segs in P.paths]
    p = np.concatenate([head, P.kp, P.rdc, counts, *points]).astype(np.float64)
    p[LENGTH] = p.size
    return p


def size(p) -> int:
    """State size: 42 (two chains) + 3 (q_d) + 4 n."""
    return OFF_DRIVE + 3 + 4 * int(p[N_MTU])


def y0(p) -> np.ndarray:
    """The initial state: both chains straight (R = I) and at rest, all else zero."""
    y = np.zeros(size(p))
    for off in (0, BODY):
        y[off + 6 : off + 15] = np.eye(3).ravel()
        y[off + 15 : off + 18] = p[BASE : BASE + 3] + [0.0, p[L] / 2, 0.0]
    return y


@nb.njit
def _s7(x):
    x = min(max(x, 0.0), 1.0)
    s = 35 * x**4 - 84 * x**5 + 70 * x**6 - 20 * x**7
    ds = 140 * x**3 - 420 * x**4 + 420 * x**5 - 140 * x**6
    return s, ds


@nb.njit
def _tip_velocity(t, p, out):
    """The commanded tip velocity v_d(t) [m/s] into `out` (3,)."""
    out[:] = 0.0
    kind = int(p[KIND])
    if kind == 2:  # circumduction
        if t > p[T0]:
            w = 2 * np.pi * p[RPM] / 60.0
            th = w * (t - p[T0])
            out[0] = -p[RC] * np.sin(th) * w
            out[2] = -p[RC] * np.cos(th) * w
        return
    s1, d1 = _s7((t - p[T0]) / p[RISE])
    s2, d2 = _s7((t - p[T0] - p[RISE] - p[DWELL]) / p[FALL])
    th = p[AMP] * (s1 - s2)
    speed = p[REACH] * p[AMP] * (d1 / p[RISE] - d2 / p[FALL])
    c, s = np.cos(th), np.sin(th)
    if kind == 0:  # flexion
        out[0], out[1] = -speed * c, -speed * s
    else:  # adduction
        out[1], out[2] = -speed * s, -speed * c


@nb.njit
def _cross_add(a, b, out, scale=1.0):
    """out += scale (a x b), 3-vectors."""
    out[0] += scale * (a[1] * b[2] - a[2] * b[1])
    out[1] += scale * (a[2] * b[0] - a[0] * b[2])
    out[2] += scale * (a[0] * b[1] - a[1] * b[0])


@nb.njit
def _point(y, off, w, p, seg, xb, pos, vel, arm):
    """World position, velocity and arm about C of body point xb of the chain at `off`
    (seg < 0: a ground point, at rest and with no arm)."""
    if seg < 0:
        pos[:] = xb
        vel[:] = 0.0
        arm[:] = 0.0
        return
    c = (0.0, p[L] / 2, 0.0)
    for i in range(3):
        arm[i] = 0.0
        for j in range(3):
            arm[i] += y[off + 6 + 3 * i + j] * (xb[j] - c[j])
        pos[i] = y[off + 15 + i] + arm[i]
        vel[i] = y[off + i] / p[MASS]
    _cross_add(w, arm, vel)


@nb.njit
def rhs_into(t, y, p, dy):
    """dy = f(t, y) of tests/reference.py's `Model.rhs`, one segment, a tip kind."""
    n = int(p[N_MTU])
    m, l, r = p[MASS], p[L], p[RAD]
    ixx = m * (3 * r**2 + l**2) / 12.0
    iinv = (1.0 / ixx, 1.0 / (m * r**2 / 2.0), 1.0 / ixx)
    w = np.empty((2, 3))  # angular velocity, inertial, per chain (virtual, real)
    F = np.zeros((2, 3))  # force and moment about C on the segment
    M = np.zeros((2, 3))
    pos, vel, arm = np.empty(3), np.empty(3), np.empty(3)
    pos2, vel2, arm2 = np.empty(3), np.empty(3), np.empty(3)
    origin, tip = np.zeros(3), np.array([0.0, l, 0.0])
    fk = np.empty(3)
    for ch in range(2):
        off = BODY * ch
        wb = np.empty(3)
        for i in range(3):
            hb = 0.0
            for j in range(3):
                hb += y[off + 6 + 3 * j + i] * y[off + 3 + j]
            wb[i] = hb * iinv[i]
        for i in range(3):
            w[ch, i] = 0.0
            for j in range(3):
                w[ch, i] += y[off + 6 + 3 * i + j] * wb[j]
        # joint: translational coupling of O11 to the base, rotational coupling, gravity
        _point(y, off, w[ch], p, 0, origin, pos, vel, arm)
        for i in range(3):
            fk[i] = -p[KT + i] * (pos[i] - p[BASE + i]) - p[RT + i] * vel[i]
        _cross_add(arm, fk, M[ch])
        for i in range(3):
            F[ch, i] += fk[i]
            for j in range(3):
                M[ch, i] += y[off + 6 + 3 * i + j] * (
                    -p[KR + j] * y[off + 18 + j] - p[RR + j] * wb[j]
                )
            F[ch, i] += m * p[G + i]
            dy[off + 15 + i] = y[off + i] / m
            dy[off + 18 + i] = wb[i]  # theta' = omega_rel, the parent being the ground
    # tip drive of the virtual chain
    vd = np.empty(3)
    _tip_velocity(t, p, vd)
    _point(y, 0, w[0], p, 0, tip, pos, vel, arm)
    for i in range(3):
        qd_dot = vd[i] - vel[i]
        fk[i] = p[KD] * y[OFF_DRIVE + i] + p[RDRIVE] * qd_dot
        F[0, i] += fk[i]
        dy[OFF_DRIVE + i] = qd_dot
    _cross_add(arm, fk, M[0])
    # MTUs: path lengths and shortening speeds on both chains, tendon loads on the real one
    o = OFF_DRIVE + 3
    start = HEADER + 3 * n
    for k in range(n):
        npts = int(p[HEADER + 2 * n + k])
        qse, qpe, pdm, eps = y[o + k], y[o + n + k], y[o + 2 * n + k], y[o + 3 * n + k]
        fse = p[KSE] * max(qse, 0.0)
        speeds = np.zeros(2)
        seg_prev = -1
        for ch in range(2):
            off = BODY * ch
            for j in range(npts):
                q = start + 4 * j
                seg = int(p[q])
                _point(y, off, w[ch], p, seg, p[q + 1 : q + 4], pos2, vel2, arm2)
                if j > 0:
                    dist = np.sqrt(np.sum((pos2 - pos) ** 2))
                    u = (pos2 - pos) / dist
                    speeds[ch] += np.sum(u * (vel - vel2))
                    if ch == 1:  # F_SE u_j pulls point j towards j + 1, and j + 1 back
                        if seg_prev >= 0:
                            F[1] += fse * u
                            _cross_add(arm, u, M[1], fse)
                        if seg >= 0:
                            F[1] -= fse * u
                            _cross_add(arm2, u, M[1], -fse)
                pos[:], vel[:], arm[:] = pos2, vel2, arm2
                seg_prev = seg
        start += 4 * npts
        sp, edot = speeds[1], speeds[0] - speeds[1]
        fpe = p[PE_A] * (np.exp(min(p[PE_B] * qpe / p[L0], 30.0)) - 1.0)
        fcf = max(0.0, p[HEADER + k] * eps + p[HEADER + n + k] * edot + p[FPT])
        qpe_dot = (fse - fpe) / p[RDE]
        dy[o + k] = pdm / p[DM] - qpe_dot - sp
        dy[o + n + k] = qpe_dot
        dy[o + 2 * n + k] = fcf - fse
        dy[o + 3 * n + k] = edot
    for ch in range(2):
        off = BODY * ch
        for i in range(3):
            dy[off + i] = F[ch, i]
            dy[off + 3 + i] = M[ch, i]
        for j in range(3):  # column j of R' = omega x R = omega x (column j of R)
            a = (y[off + 6 + j], y[off + 9 + j], y[off + 12 + j])
            dy[off + 6 + j] = w[ch, 1] * a[2] - w[ch, 2] * a[1]
            dy[off + 9 + j] = w[ch, 2] * a[0] - w[ch, 0] * a[2]
            dy[off + 12 + j] = w[ch, 0] * a[1] - w[ch, 1] * a[0]


@nb.njit
def rhs(t, y, p):
    """f(t, y) [SI units per s] for parameters `p` (`pack`)."""
    dy = np.empty_like(y)
    rhs_into(t, y, p, dy)
    return dy


@nb.cfunc(lsoda_sig)
def _lsoda_rhs(t, u, du, p):
    params = nb.carray(p, (int(nb.carray(p, (HEADER,))[LENGTH]),))
    params[NFEV] += 1.0
    neq = OFF_DRIVE + 3 + 4 * int(params[N_MTU])
    rhs_into(t, nb.carray(u, (neq,)), params, nb.carray(du, (neq,)))


LSODA_RHS = _lsoda_rhs.address  # the cfunc's address, for numbalsoda.lsoda


def simulate(p, rtol, atol, t_eval, mxstep=100_000):
    """numbalsoda LSODA from `y0(p)` at t = 0 [s]: the states at `t_eval` [s] (ascending,
    from 0), (T, size), and the number of rhs calls (its finite-difference Jacobians
    included). Like `reference.simulate`, circumduction restarts at t_start, where the
    commanded velocity jumps."""
    p = np.array(p, dtype=np.float64)
    p[NFEV] = 0.0
    t_eval = np.asarray(t_eval, dtype=np.float64)
    cuts = [0.0, t_eval[-1]]
    if int(p[KIND]) == 2 and 0.0 < p[T0] < t_eval[-1]:
        cuts = [0.0, p[T0], t_eval[-1]]
    y, chunks = y0(p), []
    for a, b in zip(cuts[:-1], cuts[1:]):
        last = b == cuts[-1]
        keep = t_eval[(t_eval >= a) & ((t_eval <= b) if last else (t_eval < b))]
        ts = np.unique(np.concatenate([[a, b], keep]))
        usol, ok = lsoda(LSODA_RHS, y, ts, data=p, rtol=rtol, atol=atol, mxstep=mxstep)
        if not ok:
            raise RuntimeError(f"numbalsoda lsoda failed on [{a:g}, {b:g}] s")
        chunks.append(usol[np.searchsorted(ts, keep)])
        y = usol[-1].copy()
    return np.concatenate(chunks), int(p[NFEV])
