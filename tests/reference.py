"""Independent NumPy + SciPy reference implementation of the model in docs/model.md.

Written apart from the JAX package and not importing it: it reads the TOML config
itself, keeps its own flat state layout, and integrates with `scipy.integrate.solve_ivp`
(Radau by default; the right-hand side is vectorised, so a finite-difference Jacobian
costs one call: `Model.jac`, which `simulate` hands to Radau, BDF and LSODA).

The model is the chain of MODEL §11 (N segments in a tree, tendons routed over several
joints); the paper's single phalange (§1-§8) is its one-segment instance and gives the
same state layout and the same right-hand side as before.

State layout (N segments, n MTUs; 61 entries for one segment and four MTUs):

    [0, 21 N)         virtual chain, segment k at 21 k:  p (3), h (3), R (9, row-major),
                      r_C (3), theta (3)
    [21 N, 42 N)      real chain, the same per segment
    [42 N, 42 N + D)  drive: q_d (3) for the tip kinds (flexion, adduction, circumduction),
                      q_r (3 N, segment-major) for the joint kinds (joints, periodic)
    then              q_SE (n), q_PE (n), p_dm (n), eps (n)

p: linear momentum, h: angular momentum about C (inertial axes), R: body to {0}, r_C:
centre of mass, theta: the joint's rotational-coupling displacement (child body axes,
theta' = omega_rel = R^T (omega - omega_parent)). Every function of states takes y of
shape (size,) or (size, ...) and works along the trailing axes.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

TIP_KINDS = ("flexion", "adduction", "circumduction")
JOINT_KINDS = ("joints", "periodic")
BODY = 21  # state entries per segment and chain


@dataclass
class RefParams:
    # segments (N)
    l: np.ndarray  # (N,) lengths
    r: np.ndarray  # (N,) radii
    m: np.ndarray  # (N,) masses
    parent: tuple  # (N,) parent index, -1 = ground
    base: np.ndarray  # (3,) ground attachment point
    # joints (N, 3)
    kt: np.ndarray
    rt: np.ndarray
    kr: np.ndarray
    rr: np.ndarray
    # drives
    kd: float
    rdrive: float
    kdr: np.ndarray  # (N, 3) joint drive stiffness (joint kinds)
    rdr: np.ndarray  # (N, 3) joint drive damping (joint kinds)
    # controller
    kp: np.ndarray  # (n,) per MTU
    rdc: np.ndarray  # (n,) per MTU
    fpt: float
    # MTUs
    kse: float
    rde: float
    a: float
    b: float
    L0: float
    dm: float
    paths: list  # per MTU: (points (v+2, 3) body coords, segments (v+2,) ints; -1 = ground)
    # trajectory
    kind: str
    amp: float
    t0: float
    rise: float
    dwell: float
    fall: float
    rc: float
    rpm: float
    freq: float
    angles: np.ndarray  # (N, 3) joint amplitudes A_k (joint kinds)
    phase: np.ndarray  # (N, 3) phases phi_k (periodic)
    # sim
    t_end: float
    save_dt: float
    g: np.ndarray

    @property
    def N(self):
        """Number of segments."""
        return self.l.shape[0]

    @property
    def n(self):
        """Number of MTUs."""
        return len(self.paths)

    @property
    def tip_kind(self):
        return self.kind in TIP_KINDS


def _per_segment(value, N, name):
    """A scalar, a 3-vector or an (N, 3) list -> (N, 3) float array."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 1 and a.shape == (3,):
        return np.tile(a, (N, 1))
    if a.shape == (N, 3):
        return a.copy()
    raise ValueError(f"{name}: expected [x, y, z] or {N} x [x, y, z], got shape {a.shape}")


def _scalars(value, N, name):
    """A float or N floats -> (N,) float array."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full(N, float(a))
    if a.shape == (N,):
        return a.copy()
    raise ValueError(f"{name}: expected a float or {N} floats, got shape {a.shape}")


def _points(value, name):
    a = np.asarray(value, dtype=float)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected a list of [x, y, z], got shape {a.shape}")
    return a


def params_from_dict(cfg: dict) -> RefParams:
    ph, jt, dr, ct, mu, tr, sim = (
        cfg["phalange"],
        cfg["joint"],
        cfg["drive"],
        cfg["controller"],
        cfg["mtu"],
        cfg["trajectory"],
        cfg["sim"],
    )
    arr = lambda v: np.array(v, dtype=float)  # noqa: E731
    length = ph["length"]
    N = len(length) if isinstance(length, (list, tuple)) else 1
    parent = tuple(int(p) for p in ph.get("parent", range(-1, N - 1)))
    if len(parent) != N or any(not (-1 <= p < k) for k, p in enumerate(parent)):
        raise ValueError(f"phalange.parent: each entry must be -1 or an earlier index: {parent}")
    kind = tr["kind"]
    if kind not in TIP_KINDS + JOINT_KINDS:
        raise ValueError(f"trajectory.kind: unknown {kind!r}")
    if len(cfg.get("command", {}).get("offsets", [])) > 0:
        raise NotImplementedError("the reference has no command.offsets")

    # MTU paths
    origins = _points(mu.get("origins", []), "mtu.origins")
    insertions = _points(mu.get("insertions", []), "mtu.insertions")
    n = origins.shape[0]
    if insertions.shape[0] != n:
        raise ValueError("mtu.origins and mtu.insertions differ in length")
    oseg = [int(s) for s in mu.get("origin_segment", [-1] * n)]
    iseg = [int(s) for s in mu.get("insertion_segment", [N - 1] * n)]
    via = mu.get("via", [[] for _ in range(n)])
    has_via = any(len(v) > 0 for v in via)
    if has_via and "via_segment" not in mu:
        raise ValueError("mtu.via_segment is required when mtu.via has points")
    vseg = mu.get("via_segment", [[] for _ in range(n)])
    if not (len(oseg) == len(iseg) == len(via) == len(vseg) == n):
        raise ValueError("mtu: per-MTU lists differ in length")
    paths = []
    for i in range(n):
        vp = _points(via[i], f"mtu.via[{i}]")
        vs = [int(s) for s in vseg[i]]
        if len(vs) != vp.shape[0]:
            raise ValueError(f"mtu.via_segment[{i}] does not match mtu.via[{i}]")
        pts = np.vstack([origins[i : i + 1], vp, insertions[i : i + 1]])
        segs = np.array([oseg[i], *vs, iseg[i]], dtype=int)
        if np.any(segs < -1) or np.any(segs >= N):
            raise ValueError(f"mtu {i}: segment index out of range: {segs}")
        paths.append((pts, segs))

    joint_kind = kind in JOINT_KINDS
    zeros = np.zeros((N, 3))
    return RefParams(
        l=_scalars(length, N, "phalange.length"),
        r=_scalars(ph["radius"], N, "phalange.radius"),
        m=_scalars(ph["mass"], N, "phalange.mass"),
        parent=parent,
        base=arr(ph.get("base", [0.0, 0.0, 0.0])),
        kt=_per_segment(jt["kt"], N, "joint.kt"),
        rt=_per_segment(jt["rt"], N, "joint.rt"),
        kr=_per_segment(jt["kr"], N, "joint.kr"),
        rr=_per_segment(jt["rr"], N, "joint.rr"),
        kd=float(dr.get("kd", 0.0)) if joint_kind else float(dr["kd"]),
        rdrive=float(dr.get("rd", 0.0)) if joint_kind else float(dr["rd"]),
        kdr=_per_segment(dr["kr"], N, "drive.kr") if joint_kind else zeros,
        rdr=_per_segment(dr["rr"], N, "drive.rr") if joint_kind else zeros,
        kp=_scalars(ct["kp"], n, "controller.kp"),
        rdc=_scalars(ct["rd"], n, "controller.rd"),
        fpt=ct["pretension"],
        kse=mu["kse"],
        rde=mu["rde"],
        a=mu["pe_a"],
        b=mu["pe_b"],
        L0=mu["rest_length"],
        dm=mu["free_mass"],
        paths=paths,
        kind=kind,
        amp=tr.get("amplitude", 0.0),
        t0=tr["t_start"],
        rise=tr.get("rise", 1.0),
        dwell=tr.get("dwell", 0.0),
        fall=tr.get("fall", 1.0),
        rc=tr.get("radius", 0.0),
        rpm=tr.get("rpm", 0.0),
        freq=tr.get("frequency", 0.0),
        angles=_per_segment(tr["angles"], N, "trajectory.angles") if joint_kind else zeros,
        phase=_per_segment(tr.get("phase", [0.0, 0.0, 0.0]), N, "trajectory.phase"),
        t_end=sim["t_end"],
        save_dt=sim["save_dt"],
        g=arr(sim.get("gravity", [0, 0, 0])),
    )


def _read(path) -> dict:
    """A TOML config; `extends = "name"` takes the sections of configs/name.toml (beside
    it), overridden key by key, a [trajectory] table as a whole."""
    path = Path(path)
    with open(path, "rb") as f:
        cfg = tomllib.load(f)
    base = cfg.pop("extends", None)
    if base is None:
        return cfg
    merged = _read(path.parent / f"{base}.toml")
    for section, table in cfg.items():
        if section == "trajectory":
            merged[section] = dict(table)
        else:
            merged.setdefault(section, {}).update(table)
    return merged


def load(path: str, overrides: dict | None = None) -> RefParams:
    cfg = _read(path)
    for key, value in (overrides or {}).items():
        section, name = key.split(".")
        cfg.setdefault(section, {})[name] = value
    return params_from_dict(cfg)


# ---------------------------------------------------------------- desired motion
def _s7(x):
    x = min(max(x, 0.0), 1.0)
    s = 35 * x**4 - 84 * x**5 + 70 * x**6 - 20 * x**7
    ds = 140 * x**3 - 420 * x**4 + 420 * x**5 - 140 * x**6
    return s, ds


def initial_bases(P: RefParams) -> np.ndarray:
    """(N, 3) base points O11 in the initial straight posture (all R = I)."""
    bases = np.zeros((P.N, 3))
    for k, p in enumerate(P.parent):
        bases[k] = P.base if p < 0 else bases[p] + np.array([0.0, P.l[p], 0.0])
    return bases


def tip_reach(P: RefParams) -> float:
    """L = |tip of the last segment - base| in the initial straight posture."""
    tip = initial_bases(P)[-1] + np.array([0.0, P.l[-1], 0.0])
    return float(np.linalg.norm(tip - P.base))


def desired(t: float, P: RefParams):
    """Commanded motion at time t.

    Tip kinds: (angle, tip position, tip velocity) of the last segment's tip.
    Joint kinds: (theta_d (N, 3), omega_d (N, 3)), child body axes.
    """
    if P.kind == "periodic":
        tau = t - P.t0
        if tau <= 0:
            return np.zeros((P.N, 3)), np.zeros((P.N, 3))
        w = 2 * math.pi * P.freq
        arg = w * tau + P.phase
        return P.angles * (np.sin(arg) - np.sin(P.phase)), P.angles * w * np.cos(arg)
    s1, d1 = _s7((t - P.t0) / P.rise)
    s2, d2 = _s7((t - P.t0 - P.rise - P.dwell) / P.fall)
    if P.kind == "joints":
        return P.angles * (s1 - s2), P.angles * (d1 / P.rise - d2 / P.fall)
    L = tip_reach(P)
    if P.kind == "circumduction":
        w = 2 * math.pi * P.rpm / 60.0
        if t <= P.t0:
            return 0.0, P.base + np.array([0.0, L, 0.0]), np.zeros(3)
        th = w * (t - P.t0)
        pos = np.array([P.rc * math.cos(th) - P.rc, L, -P.rc * math.sin(th)])
        vel = np.array([-P.rc * math.sin(th) * w, 0.0, -P.rc * math.cos(th) * w])
        return th, P.base + pos, vel
    th = P.amp * (s1 - s2)
    thd = P.amp * (d1 / P.rise - d2 / P.fall)
    c, s = math.cos(th), math.sin(th)
    if P.kind == "flexion":
        return th, P.base + L * np.array([-s, c, 0.0]), L * thd * np.array([-c, -s, 0.0])
    if P.kind == "adduction":
        return th, P.base + L * np.array([0.0, c, -s]), L * thd * np.array([0.0, -s, -c])
    raise ValueError(P.kind)


# ---------------------------------------------------------------- dynamics
def _cross(a, b):
    """Cross product along axis 0 of (3, ...) arrays."""
    return np.stack(
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    )


def _skew(w):
    z = np.zeros_like(w[0])
    return np.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def _dot(a, b):
    return np.sum(a * b, axis=0)


@dataclass
class _Seg:
    """Kinematics of one segment at state(s) y: arrays (3, ...) or (3, 3, ...)."""

    p: np.ndarray
    h: np.ndarray
    R: np.ndarray
    rc: np.ndarray
    th: np.ndarray
    w: np.ndarray  # angular velocity, inertial
    wb: np.ndarray  # angular velocity, body
    v: np.ndarray  # COM velocity
    wrel: np.ndarray  # joint relative angular velocity, child body axes


class Model:
    def __init__(self, P: RefParams):
        self.P = P
        N, n = P.N, P.n
        self.N, self.n = N, n
        self.off_virtual = 0
        self.off_real = BODY * N
        self.off_drive = 2 * BODY * N
        self.n_drive = 3 if P.tip_kind else 3 * N
        self.off_mtu = self.off_drive + self.n_drive
        self.size = self.off_mtu + 4 * n
        self.c = np.stack([np.array([0.0, lk / 2, 0.0]) for lk in P.l])  # (N, 3) COM, body
        self.tip = np.stack([np.array([0.0, lk, 0.0]) for lk in P.l])  # (N, 3) O12, body
        ixx = P.m * (3 * P.r**2 + P.l**2) / 12.0
        self.Iinv = 1.0 / np.stack([ixx, P.m * P.r**2 / 2.0, ixx], axis=1)  # (N, 3)

    # ------------------------------------------------------------ state access
    def y0(self):
        y = np.zeros(self.size)
        bases = initial_bases(self.P)
        for off in (self.off_virtual, self.off_real):
            for k in range(self.N):
                o = off + BODY * k
                y[o + 6 : o + 15] = np.eye(3).ravel()
                y[o + 15 : o + 18] = bases[k] + self.c[k]
        return y

    def _mtu_states(self, y):
        o, n = self.off_mtu, self.n
        return tuple(y[o + j * n : o + (j + 1) * n] for j in range(4))  # q_SE, q_PE, p_dm, eps

    def _chain(self, y, off):
        """Per-segment kinematics of the chain whose block starts at `off`."""
        e = (slice(None),) + (None,) * (y.ndim - 1)
        segs = []
        for k in range(self.N):
            o = off + BODY * k
            p = y[o : o + 3]
            h = y[o + 3 : o + 6]
            R = y[o + 6 : o + 15].reshape((3, 3) + y.shape[1:])
            wb = np.einsum("ji...,j...->i...", R, h) * self.Iinv[k][e]
            w = np.einsum("ij...,j...->i...", R, wb)
            par = self.P.parent[k]
            if par < 0:
                wrel = wb  # = R^T (omega - 0)
            else:
                wrel = np.einsum("ji...,j...->i...", R, w - segs[par].w)
            segs.append(
                _Seg(
                    p=p,
                    h=h,
                    R=R,
                    rc=y[o + 15 : o + 18],
                    th=y[o + 18 : o + 21],
                    w=w,
                    wb=wb,
                    v=p / self.P.m[k],
                    wrel=wrel,
                )
            )
        return segs

    def _point(self, chain, k, xb, like):
        """World position, velocity and arm about C of point xb (3,) of segment k
        (k = -1: a ground point). `like` is any (3, ...) array of the state's shape."""
        if k < 0:
            e = (slice(None),) + (None,) * (like.ndim - 1)
            zero = np.zeros_like(like)
            return xb[e] + zero, zero, zero
        s = chain[k]
        arm = np.einsum("ij...,j->i...", s.R, xb - self.c[k])
        return s.rc + arm, s.v + _cross(s.w, arm), arm

    # ------------------------------------------------------------ loads
    @staticmethod
    def _apply(F, M, k, arm, force):
        """Add `force` acting at the point of segment k whose arm about C is `arm`
        (k = -1, the ground: nothing)."""
        if k < 0:
            return
        F[k] = F[k] + force
        M[k] = M[k] + _cross(arm, force)

    def _joint_loads(self, chain, F, M):
        """Joint couplings (translational at O11/A_k, rotational) and gravity."""
        P = self.P
        like = chain[0].rc
        e = (slice(None),) + (None,) * (like.ndim - 1)
        for k in range(self.N):
            s, par = chain[k], P.parent[k]
            o11, v11, arm11 = self._point(chain, k, np.zeros(3), like)
            if par < 0:
                a_pos, a_vel, arm_a = self._point(chain, -1, P.base, like)
            else:
                a_pos, a_vel, arm_a = self._point(chain, par, self.tip[par], like)
            Fk = -P.kt[k][e] * (o11 - a_pos) - P.rt[k][e] * (v11 - a_vel)
            tau = np.einsum("ij...,j...->i...", s.R, -P.kr[k][e] * s.th - P.rr[k][e] * s.wrel)
            self._apply(F, M, k, arm11, Fk)
            M[k] = M[k] + tau
            if par >= 0:
                self._apply(F, M, par, arm_a, -Fk)
                M[par] = M[par] - tau
            F[k] = F[k] + P.m[k] * P.g[e]

    def _paths(self, chain, like):
        """Per MTU: (positions, velocities, arms) of its path points, unit vectors u_j,
        length L and shortening speed s = -dL/dt, on the given chain."""
        out = []
        for pts, segs in self.P.paths:
            q = [self._point(chain, int(k), x, like) for x, k in zip(pts, segs)]
            u, length, speed = [], 0.0, 0.0
            for j in range(len(q) - 1):
                d = q[j + 1][0] - q[j][0]
                dist = np.sqrt(_dot(d, d))
                uj = d / dist
                u.append(uj)
                length = length + dist
                speed = speed + _dot(uj, q[j][1] - q[j + 1][1])
            out.append((q, u, length, speed))
        return out

    def _mtu_loads(self, geom, fse, F, M):
        """Tendon tension on the real chain: F_SE (u_j - u_{j-1}) at every path point."""
        for i, (_, segs) in enumerate(self.P.paths):
            q, u, _, _ = geom[i]
            nseg = len(u)
            for j, k in enumerate(segs):
                dirn = (u[j] if j < nseg else 0.0) - (u[j - 1] if j > 0 else 0.0)
                self._apply(F, M, int(k), q[j][2], fse[i] * dirn)

    def mtu_loads(self, y):
        """(F, M): per-segment force and moment about C, (N, 3, ...), of the tendons alone
        on the real chain (for power checks: sum F.v_C + M.omega = sum F_SE s)."""
        real = self._chain(y, self.off_real)
        like = real[0].rc
        F = [np.zeros_like(like) for _ in range(self.N)]
        M = [np.zeros_like(like) for _ in range(self.N)]
        mtu = self.mtus(y)
        self._mtu_loads(self._paths(real, like), mtu["f_se"], F, M)
        return np.asarray(F), np.asarray(M)

    # ------------------------------------------------------------ right-hand side
    def rhs(self, t, y):
        P, N, n = self.P, self.N, self.n
        dy = np.zeros_like(y)
        e = (slice(None),) + (None,) * (y.ndim - 1)
        virt = self._chain(y, self.off_virtual)
        real = self._chain(y, self.off_real)
        like = virt[0].rc
        zero = lambda: [np.zeros_like(like) for _ in range(N)]  # noqa: E731
        FV, MV, FR, MR = zero(), zero(), zero(), zero()
        self._joint_loads(virt, FV, MV)
        self._joint_loads(real, FR, MR)

        # drive of the virtual chain
        od = self.off_drive
        if P.tip_kind:
            vd = desired(t, P)[2][e]
            _, vtip, arm_tip = self._point(virt, N - 1, self.tip[N - 1], like)
            qd = y[od : od + 3]
            qd_dot = vd - vtip
            Fd = P.kd * qd + P.rdrive * qd_dot
            self._apply(FV, MV, N - 1, arm_tip, Fd)
            dy[od : od + 3] = qd_dot
        else:
            wd = desired(t, P)[1]
            for k in range(N):
                qr = y[od + 3 * k : od + 3 * k + 3]
                qr_dot = wd[k][e] - virt[k].wrel
                ck = P.kdr[k][e] * qr + P.rdr[k][e] * qr_dot
                tau = np.einsum("ij...,j...->i...", virt[k].R, ck)
                MV[k] = MV[k] + tau
                if P.parent[k] >= 0:
                    MV[P.parent[k]] = MV[P.parent[k]] - tau
                dy[od + 3 * k : od + 3 * k + 3] = qr_dot

        # MTUs: internal states and tendon loads on the real chain
        if n:
            mtu, geom = self._mtus(y, virt, real)
            o = self.off_mtu
            dy[o : o + n] = mtu["sdm"] - mtu["qpe_dot"] - mtu["sp"]
            dy[o + n : o + 2 * n] = mtu["qpe_dot"]
            dy[o + 2 * n : o + 3 * n] = mtu["f_cf"] - mtu["f_se"]
            dy[o + 3 * n : o + 4 * n] = mtu["eps_dot"]
            self._mtu_loads(geom, mtu["f_se"], FR, MR)

        for off, chain, F, M in ((self.off_virtual, virt, FV, MV), (self.off_real, real, FR, MR)):
            for k, s in enumerate(chain):
                o = off + BODY * k
                dy[o : o + 3] = F[k]
                dy[o + 3 : o + 6] = M[k]
                dRdt = np.einsum("ik...,kj...->ij...", _skew(s.w), s.R)
                dy[o + 6 : o + 15] = dRdt.reshape(dy[o + 6 : o + 15].shape)
                dy[o + 15 : o + 18] = s.v
                dy[o + 18 : o + 21] = s.wrel
        return dy

    def jac(self, t, y, floor=1e-6):
        """Forward-difference Jacobian from one vectorised rhs call, with steps
        sqrt(eps) max(|y_j|, floor). (SciPy's own num_jac, given atol as its floor, takes
        steps of ~1e-20 on the many state entries that sit near zero and grows its step
        factor tenfold per Jacobian on the columns that nothing reads, such as the angle
        of a free joint axis; on long runs that overflows to NaN.)"""
        y = np.asarray(y, dtype=float)
        f = self.rhs(t, y)
        h = (y + np.sqrt(np.finfo(float).eps) * np.maximum(np.abs(y), floor)) - y
        return (self.rhs(t, y[:, None] + np.diag(h)) - f[:, None]) / h

    # ------------------------------------------------------------ MTUs
    def _mtus(self, y, virt, real):
        P, n = self.P, self.n
        like = virt[0].rc
        qse, qpe, pdm, eps = self._mtu_states(y)
        geom = self._paths(real, like)
        vgeom = self._paths(virt, like)
        keys = ("u", "arm", "sp", "eps_dot", "f_cf", "f_se", "f_pe", "qpe_dot")
        out = {k: [] for k in keys + ("length", "virtual_length")}
        for i in range(n):
            q, u, length, sp = geom[i]
            _, _, vlength, svirt = vgeom[i]
            edot = svirt - sp
            Fse = P.kse * np.maximum(qse[i], 0.0)
            x = np.minimum(P.b * qpe[i] / P.L0, 30.0)
            Fpe = P.a * (np.exp(x) - 1.0)
            values = dict(
                u=-u[-1],  # pull direction at the insertion
                arm=q[-1][2],  # insertion's arm about its segment's C
                sp=sp,
                eps_dot=edot,
                f_cf=np.maximum(0.0, P.kp[i] * eps[i] + P.rdc[i] * edot + P.fpt),
                f_se=Fse,
                f_pe=Fpe,
                qpe_dot=(Fse - Fpe) / P.rde,
                length=length,
                virtual_length=vlength,
            )
            for k, v in values.items():
                out[k].append(v)
        res = {}
        for k, v in out.items():
            if n:
                res[k] = np.asarray(v)
            else:
                res[k] = np.zeros((0,) + like.shape if k in ("u", "arm") else (0,) + y.shape[1:])
        res["sdm"] = pdm / P.dm
        return res, geom

    def mtus(self, y):
        """Per-MTU quantities (leading axis: MTU) of state(s) y: pull direction u and arm
        at the insertion, real (sp) and virtual-minus-real (eps_dot) shortening speeds,
        forces, q_PE rate, path lengths, free-end speed sdm."""
        virt = self._chain(y, self.off_virtual)
        real = self._chain(y, self.off_real)
        return self._mtus(y, virt, real)[0]

    # ------------------------------------------------------------ outputs
    def outputs(self, ts, Y):
        """Named outputs on the grid: COM, orientation, joint angles, tips, MTU states and
        forces (segment axis after time; MTU axis after time)."""
        P, N = self.P, self.N
        out = {"t": ts}
        for name, off in (("virtual", self.off_virtual), ("real", self.off_real)):
            com, rot, ang, tip = [], [], [], []
            for k in range(N):
                o = off + BODY * k
                R = Y[o + 6 : o + 15].reshape(3, 3, -1)
                arm = np.einsum("ijt,j->it", R, self.tip[k] - self.c[k])
                com.append(Y[o + 15 : o + 18].T)
                rot.append(np.moveaxis(R, -1, 0))
                ang.append(Y[o + 18 : o + 21].T)
                tip.append((Y[o + 15 : o + 18] + arm).T)
            out[f"{name}_com"] = np.stack(com, axis=1)
            out[f"{name}_rot"] = np.stack(rot, axis=1)
            out[f"{name}_angle"] = np.stack(ang, axis=1)
            out[f"{name}_segment_tip"] = np.stack(tip, axis=1)
            out[f"{name}_tip"] = out[f"{name}_segment_tip"][:, -1]
        if not P.tip_kind:
            out["desired_angle"] = np.stack([desired(t, P)[0] for t in ts])
        qse, qpe, _, eps = self._mtu_states(Y)
        out["q_se"], out["q_pe"], out["eps"] = qse.T, qpe.T, eps.T
        mtu = self.mtus(Y)
        for name in ("f_se", "f_pe", "f_cf", "eps_dot"):
            out[name] = mtu[name].T
        out["f_de"] = out["f_se"] - out["f_pe"]
        out["tendon_length"] = mtu["length"].T
        out["virtual_tendon_length"] = mtu["virtual_length"].T
        return out


def simulate(P: RefParams, rtol=1e-9, atol=1e-12, method="Radau", jac=True):
    """Integrate from rest to t_end with SciPy's `method`, given `Model.jac` (one
    vectorised rhs call per Jacobian) unless `jac` is false (for LSODA: it then differences
    one column per rhs call, ~6x slower on the phalange); returns a dict of named outputs
    on the save grid:
    t (T,); {real,virtual}_com, _angle, _segment_tip (T, N, 3); {real,virtual}_rot
    (T, N, 3, 3); {real,virtual}_tip (T, 3), the last segment's tip; desired_angle
    (T, N, 3) for the joint kinds; per MTU (T, n): q_se, q_pe, eps, f_se, f_pe, f_cf,
    f_de, eps_dot, tendon_length (path length), virtual_tendon_length; nfev."""
    model = Model(P)
    ts = np.linspace(0.0, P.t_end, int(round(P.t_end / P.save_dt)) + 1)
    # Integrate piecewise across the jump of the commanded velocity at t_start
    # (circumduction's v_d, periodic's omega_d).
    cuts = [0.0, P.t_end]
    if P.kind in ("circumduction", "periodic") and 0.0 < P.t0 < P.t_end:
        cuts = [0.0, P.t0, P.t_end]
    y, chunks, nfev = model.y0(), [], 0
    for a, b in zip(cuts[:-1], cuts[1:]):
        last = b == P.t_end
        t_eval = ts[(ts >= a) & (ts <= b)] if last else np.append(ts[(ts >= a) & (ts < b)], b)
        sol = solve_ivp(
            model.rhs,
            (a, b),
            y,
            method=method,
            t_eval=t_eval,
            rtol=rtol,
            atol=atol,
            vectorized=True,
            **({"jac": model.jac} if jac and method in ("Radau", "BDF", "LSODA") else {}),
        )
        if not sol.success:
            raise RuntimeError(sol.message)
        chunks.append(sol.y if last else sol.y[:, :-1])
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    out = model.outputs(ts, np.concatenate(chunks, axis=1))
    out["nfev"] = nfev
    return out
