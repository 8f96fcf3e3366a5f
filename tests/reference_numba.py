"""The right-hand side of tests/reference.py in numba, integrated by numbalsoda's LSODA.

What a researcher who needs no gradients could write instead of jaxphal: the chain of
segments (the phalange, N = 1, or the finger) with its drive (tip kinds flexion,
adduction, circumduction; joint kinds joints, periodic) and MTU paths of any number of
points on the ground or any segment, in the state layout of tests/reference.py (61
entries for the phalange's four MTUs, 159 for the finger), as an `@njit` function
`rhs(t, y, p)` of a flat float64 parameter array `p` (`pack`), and a numba `cfunc` of
`numbalsoda.lsoda_sig` for `numbalsoda.lsoda` (its finite-difference Jacobian; it counts
its calls in `p[NFEV]`). Needs numba and numbalsoda (the `lsoda` extra); `jaxphal bench
--only lsoda` times it.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numbalsoda import lsoda, lsoda_sig

KINDS = ("flexion", "adduction", "circumduction", "joints", "periodic")  # < 3: tip kinds
BODY = 21  # state entries per segment: p, h, R (row-major), r_C, theta

# Slots of the packed parameter array (SI units). Scalars, the 3-vectors BASE and G; from
# HEADER one record of SEG entries per segment (parent, l, r, m, then the 3-vectors
# kt, rt, kr, rr, drive kr, drive rr, joint amplitudes, phases); then the MTUs: K_P (n),
# R_D (n), path point counts (n), then per path point (segment, x, y, z). NFEV counts the
# cfunc's calls, LENGTH is the array's length.
NFEV, LENGTH, N_SEG, N_MTU, KIND, KD, RDRIVE, FPT, KSE, RDE, PE_A, PE_B, L0, DM = range(14)
AMP, T0, RISE, DWELL, FALL, RC, RPM, FREQ, REACH = range(14, 23)
BASE, G = 23, 26
HEADER = 29
PARENT, LEN, RAD, MASS, KT, RT, KR, RR, KDR, RDR, ANGLES, PHASE = (0, 1, 2, 3, *range(4, 28, 3))
SEG = 28


def pack(P) -> np.ndarray:
    """Flat float64 parameters of a `reference.RefParams`."""
    N, n = P.N, P.n
    head = np.zeros(HEADER)
    bases = np.zeros((N, 3))  # the straight chain's joint points, for the tip's reach
    for k, par in enumerate(P.parent):
        bases[k] = P.base if par < 0 else bases[par] + [0.0, P.l[par], 0.0]
    scalars = {
        N_SEG: N,
        N_MTU: n,
        KIND: KINDS.index(P.kind),
        KD: P.kd,
        RDRIVE: P.rdrive,
        FPT: P.fpt,
        KSE: P.kse,
        RDE: P.rde,
        PE_A: P.a,
        PE_B: P.b,
        L0: P.L0,
        DM: P.dm,
        AMP: P.amp,
        T0: P.t0,
        RISE: P.rise,
        DWELL: P.dwell,
        FALL: P.fall,
        RC: P.rc,
        RPM: P.rpm,
        FREQ: P.freq,
        REACH: np.linalg.norm(bases[-1] + [0.0, P.l[-1], 0.0] - P.base),
    }
    for slot, value in scalars.items():
        head[slot] = value
    head[BASE : BASE + 3], head[G : G + 3] = P.base, P.g
    segs = [
        np.concatenate(
            [
                [P.parent[k], P.l[k], P.r[k], P.m[k]],
                *(a[k] for a in (P.kt, P.rt, P.kr, P.rr, P.kdr, P.rdr, P.angles, P.phase)),
            ]
        )
        for k in range(N)
    ]
    points = [np.column_stack([segs_, pts]).ravel() for pts, segs_ in P.paths]
    counts = [len(segs_) for _, segs_ in P.paths]
    p = np.concatenate([head, *segs, P.kp, P.rdc, counts, *points]).astype(np.float64)
    p[LENGTH] = p.size
    return p


def kp_slots(p) -> slice:
    """Where `p` holds the per-MTU gains K_P [N/m]."""
    start = HEADER + SEG * int(p[N_SEG])
    return slice(start, start + int(p[N_MTU]))


@nb.njit
def _layout(p):
    """(N, n, offset of the drive states, offset of the MTU states)."""
    N, n = int(p[N_SEG]), int(p[N_MTU])
    od = 2 * BODY * N
    return N, n, od, od + (3 if p[KIND] < 3 else 3 * N)


def size(p) -> int:
    """State size: 42 N (two chains) + 3 (tip kinds) or 3 N (joint kinds) + 4 n."""
    return _layout(p)[3] + 4 * int(p[N_MTU])


def real_com(p) -> np.ndarray:
    """(N, 3) indices of the real chain's centres of mass [m] in the state."""
    N = int(p[N_SEG])
    return BODY * N + BODY * np.arange(N)[:, None] + 15 + np.arange(3)


def y0(p) -> np.ndarray:
    """The initial state: both chains straight (R = I) and at rest, all else zero."""
    N = int(p[N_SEG])
    y, bases = np.zeros(size(p)), np.zeros((N, 3))
    for k in range(N):
        s = HEADER + SEG * k
        par = int(p[s + PARENT])
        if par < 0:
            bases[k] = p[BASE : BASE + 3]
        else:  # the parent's tip
            bases[k] = bases[par] + [0.0, p[HEADER + SEG * par + LEN], 0.0]
        for off in (0, BODY * N):
            o = off + BODY * k
            y[o + 6 : o + 15] = np.eye(3).ravel()
            y[o + 15 : o + 18] = bases[k] + [0.0, p[s + LEN] / 2, 0.0]
    return y


@nb.njit
def _s7(x):
    x = min(max(x, 0.0), 1.0)
    s = 35 * x**4 - 84 * x**5 + 70 * x**6 - 20 * x**7
    ds = 140 * x**3 - 420 * x**4 + 420 * x**5 - 140 * x**6
    return s, ds


@nb.njit
def _command(t, p, out):
    """The commanded velocity at t into `out`: the tip's v_d [m/s] (3,) for the tip kinds,
    the joints' omega_d [rad/s] (N, 3) in child body axes for the joint kinds."""
    out[:] = 0.0
    kind = int(p[KIND])
    if kind == 2:  # circumduction
        if t > p[T0]:
            w = 2 * np.pi * p[RPM] / 60.0
            th = w * (t - p[T0])
            out[0, 0] = -p[RC] * np.sin(th) * w
            out[0, 2] = -p[RC] * np.cos(th) * w
        return
    if kind == 4:  # periodic
        if t > p[T0]:
            w = 2 * np.pi * p[FREQ]
            for k in range(out.shape[0]):
                s = HEADER + SEG * k
                for i in range(3):
                    out[k, i] = p[s + ANGLES + i] * w * np.cos(w * (t - p[T0]) + p[s + PHASE + i])
        return
    s1, d1 = _s7((t - p[T0]) / p[RISE])
    s2, d2 = _s7((t - p[T0] - p[RISE] - p[DWELL]) / p[FALL])
    rate = d1 / p[RISE] - d2 / p[FALL]
    if kind == 3:  # joints
        for k in range(out.shape[0]):
            for i in range(3):
                out[k, i] = p[HEADER + SEG * k + ANGLES + i] * rate
        return
    th = p[AMP] * (s1 - s2)
    speed = p[REACH] * p[AMP] * rate
    c, s = np.cos(th), np.sin(th)
    if kind == 0:  # flexion
        out[0, 0], out[0, 1] = -speed * c, -speed * s
    else:  # adduction
        out[0, 1], out[0, 2] = -speed * s, -speed * c


@nb.njit
def _cross_add(a, b, out, scale=1.0):
    """out += scale (a x b), 3-vectors."""
    out[0] += scale * (a[1] * b[2] - a[2] * b[1])
    out[1] += scale * (a[2] * b[0] - a[0] * b[2])
    out[2] += scale * (a[0] * b[1] - a[1] * b[0])


@nb.njit
def _point(y, off, w, p, seg, xb, pos, vel, arm):
    """World position, velocity and arm about C of body point xb of segment `seg` of the
    chain at `off`, whose angular velocities are w (N, 3) (seg < 0: a ground point, at
    rest and with no arm)."""
    if seg < 0:
        pos[:] = xb
        vel[:] = 0.0
        arm[:] = 0.0
        return
    o, s = off + BODY * seg, HEADER + SEG * seg
    c = (0.0, p[s + LEN] / 2, 0.0)
    for i in range(3):
        arm[i] = 0.0
        for j in range(3):
            arm[i] += y[o + 6 + 3 * i + j] * (xb[j] - c[j])
        pos[i] = y[o + 15 + i] + arm[i]
        vel[i] = y[o + i] / p[s + MASS]
    _cross_add(w[seg], arm, vel)


@nb.njit
def _apply(F, M, seg, arm, force, scale=1.0):
    """Add scale * force acting at the point of `seg` whose arm about C is `arm` (seg < 0,
    the ground: nothing)."""
    if seg >= 0:
        for i in range(3):
            F[seg, i] += scale * force[i]
        _cross_add(arm, force, M[seg], scale)


@nb.njit
def rhs_into(t, y, p, dy):
    """dy = f(t, y) of tests/reference.py's `Model.rhs`."""
    N, n, od, om = _layout(p)
    tip_kind = p[KIND] < 3
    w = np.empty((2, N, 3))  # angular velocity, inertial, per chain (virtual, real)
    wb = np.empty((2, N, 3))  # the same in body axes
    wrel = np.empty((2, N, 3))  # joint relative angular velocity, child body axes
    F = np.zeros((2, N, 3))  # force and moment about C per segment
    M = np.zeros((2, N, 3))
    pos, vel, arm = np.empty(3), np.empty(3), np.empty(3)
    pos2, vel2, arm2 = np.empty(3), np.empty(3), np.empty(3)
    origin, xb, fk, tau, dw = np.zeros(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for ch in range(2):
        for k in range(N):
            o, s = BODY * (ch * N + k), HEADER + SEG * k
            par = int(p[s + PARENT])
            m, l, r = p[s + MASS], p[s + LEN], p[s + RAD]
            ixx = m * (3 * r**2 + l**2) / 12.0
            iinv = (1.0 / ixx, 1.0 / (m * r**2 / 2.0), 1.0 / ixx)
            for i in range(3):
                hb = 0.0
                for j in range(3):
                    hb += y[o + 6 + 3 * j + i] * y[o + 3 + j]
                wb[ch, k, i] = hb * iinv[i]
            for i in range(3):
                w[ch, k, i] = 0.0
                for j in range(3):
                    w[ch, k, i] += y[o + 6 + 3 * i + j] * wb[ch, k, j]
            if par < 0:  # R^T omega
                wrel[ch, k] = wb[ch, k]
                continue
            for i in range(3):
                dw[i] = w[ch, k, i] - w[ch, par, i]
            for i in range(3):  # R^T (omega - omega_parent)
                wrel[ch, k, i] = 0.0
                for j in range(3):
                    wrel[ch, k, i] += y[o + 6 + 3 * j + i] * dw[j]
    for ch in range(2):
        off = BODY * N * ch
        for k in range(N):  # joint couplings of O11 to the parent's tip, and gravity
            o, s = off + BODY * k, HEADER + SEG * k
            par = int(p[s + PARENT])
            _point(y, off, w[ch], p, k, origin, pos, vel, arm)
            if par < 0:
                _point(y, off, w[ch], p, -1, p[BASE : BASE + 3], pos2, vel2, arm2)
            else:
                xb[:] = (0.0, p[HEADER + SEG * par + LEN], 0.0)
                _point(y, off, w[ch], p, par, xb, pos2, vel2, arm2)
            for i in range(3):
                fk[i] = -p[s + KT + i] * (pos[i] - pos2[i]) - p[s + RT + i] * (vel[i] - vel2[i])
            for i in range(3):
                tau[i] = 0.0
                for j in range(3):
                    tau[i] += y[o + 6 + 3 * i + j] * (
                        -p[s + KR + j] * y[o + 18 + j] - p[s + RR + j] * wrel[ch, k, j]
                    )
            _apply(F[ch], M[ch], k, arm, fk)
            _apply(F[ch], M[ch], par, arm2, fk, -1.0)
            for i in range(3):
                M[ch, k, i] += tau[i]
                if par >= 0:
                    M[ch, par, i] -= tau[i]
                F[ch, k, i] += p[s + MASS] * p[G + i]
    # drive of the virtual chain: a spring-damper at the tip, or torques at the joints
    cmd = np.empty((1 if tip_kind else N, 3))
    _command(t, p, cmd)
    if tip_kind:
        xb[:] = (0.0, p[HEADER + SEG * (N - 1) + LEN], 0.0)
        _point(y, 0, w[0], p, N - 1, xb, pos, vel, arm)
        for i in range(3):
            dy[od + i] = cmd[0, i] - vel[i]
            fk[i] = p[KD] * y[od + i] + p[RDRIVE] * dy[od + i]
        _apply(F[0], M[0], N - 1, arm, fk)
    else:
        for k in range(N):
            o, s = BODY * k, HEADER + SEG * k
            par = int(p[s + PARENT])
            for i in range(3):
                dy[od + 3 * k + i] = cmd[k, i] - wrel[0, k, i]
                fk[i] = p[s + KDR + i] * y[od + 3 * k + i] + p[s + RDR + i] * dy[od + 3 * k + i]
            for i in range(3):
                tau[i] = 0.0
                for j in range(3):
                    tau[i] += y[o + 6 + 3 * i + j] * fk[j]
                M[0, k, i] += tau[i]
                if par >= 0:
                    M[0, par, i] -= tau[i]
    # MTUs: path lengths and shortening speeds on both chains, tendon loads on the real one
    start = HEADER + SEG * N + 3 * n
    for k in range(n):
        npts = int(p[HEADER + SEG * N + 2 * n + k])
        qse, qpe, pdm, eps = y[om + k], y[om + n + k], y[om + 2 * n + k], y[om + 3 * n + k]
        fse = p[KSE] * max(qse, 0.0)
        speeds = np.zeros(2)
        for ch in range(2):
            off = BODY * N * ch
            seg_prev = -1
            for j in range(npts):
                q = start + 4 * j
                seg = int(p[q])
                _point(y, off, w[ch], p, seg, p[q + 1 : q + 4], pos2, vel2, arm2)
                if j > 0:
                    dist = np.sqrt(np.sum((pos2 - pos) ** 2))
                    u = (pos2 - pos) / dist
                    speeds[ch] += np.sum(u * (vel - vel2))
                    if ch == 1:  # F_SE u_j pulls point j towards j + 1, and j + 1 back
                        _apply(F[1], M[1], seg_prev, arm, u, fse)
                        _apply(F[1], M[1], seg, arm2, u, -fse)
                pos[:], vel[:], arm[:] = pos2, vel2, arm2
                seg_prev = seg
        start += 4 * npts
        sp, edot = speeds[1], speeds[0] - speeds[1]
        fpe = p[PE_A] * (np.exp(min(p[PE_B] * qpe / p[L0], 30.0)) - 1.0)
        gains = HEADER + SEG * N
        fcf = max(0.0, p[gains + k] * eps + p[gains + n + k] * edot + p[FPT])
        qpe_dot = (fse - fpe) / p[RDE]
        dy[om + k] = pdm / p[DM] - qpe_dot - sp
        dy[om + n + k] = qpe_dot
        dy[om + 2 * n + k] = fcf - fse
        dy[om + 3 * n + k] = edot
    for ch in range(2):
        for k in range(N):
            o, s = BODY * (ch * N + k), HEADER + SEG * k
            for i in range(3):
                dy[o + i] = F[ch, k, i]
                dy[o + 3 + i] = M[ch, k, i]
                dy[o + 15 + i] = y[o + i] / p[s + MASS]
                dy[o + 18 + i] = wrel[ch, k, i]
            wk = w[ch, k]
            for j in range(3):  # column j of R' = omega x R = omega x (column j of R)
                a = (y[o + 6 + j], y[o + 9 + j], y[o + 12 + j])
                dy[o + 6 + j] = wk[1] * a[2] - wk[2] * a[1]
                dy[o + 9 + j] = wk[2] * a[0] - wk[0] * a[2]
                dy[o + 12 + j] = wk[0] * a[1] - wk[1] * a[0]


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
    neq = _layout(params)[3] + 4 * int(params[N_MTU])
    rhs_into(t, nb.carray(u, (neq,)), params, nb.carray(du, (neq,)))


LSODA_RHS = _lsoda_rhs.address  # the cfunc's address, for numbalsoda.lsoda


def simulate(p, rtol, atol, t_eval, mxstep=100_000):
    """numbalsoda LSODA from `y0(p)` at t = 0 [s]: the states at `t_eval` [s] (ascending,
    from 0), (T, size), and the number of rhs calls (its finite-difference Jacobians
    included). Like `reference.simulate`, circumduction and the periodic kind restart at
    t_start, where the commanded velocity jumps."""
    p = np.array(p, dtype=np.float64)
    p[NFEV] = 0.0
    t_eval = np.asarray(t_eval, dtype=np.float64)
    cuts = [0.0, t_eval[-1]]
    if int(p[KIND]) in (2, 4) and 0.0 < p[T0] < t_eval[-1]:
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
