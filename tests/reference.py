"""Independent NumPy + SciPy reference implementation of the model in docs/model.md.

Written apart from the JAX package and not importing it: it reads the TOML config
itself, keeps its own flat state layout, and integrates with `scipy.integrate.solve_ivp`
(Radau, vectorised right-hand side so the finite-difference Jacobian is cheap).

State layout (61 entries for four MTUs), for the virtual body then the real body:
    p (3), h (3), R (9, row-major), r_C (3), theta_b (3)
then q_d (3), and per MTU q_SE, q_PE, p_dm, eps (n each).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp


@dataclass
class RefParams:
    l: float
    r: float
    m: float
    kt: np.ndarray
    rt: np.ndarray
    kr: np.ndarray
    rr: np.ndarray
    kd: float
    rdrive: float
    kp: float
    rdc: float
    fpt: float
    kse: float
    rde: float
    a: float
    b: float
    L0: float
    dm: float
    P: np.ndarray  # (n, 3) body coordinates
    H: np.ndarray  # (n, 3) inertial
    kind: str
    amp: float
    t0: float
    rise: float
    dwell: float
    fall: float
    rc: float
    rpm: float
    t_end: float
    save_dt: float
    g: np.ndarray

    @property
    def n(self):
        return self.P.shape[0]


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
    return RefParams(
        l=ph["length"],
        r=ph["radius"],
        m=ph["mass"],
        kt=arr(jt["kt"]),
        rt=arr(jt["rt"]),
        kr=arr(jt["kr"]),
        rr=arr(jt["rr"]),
        kd=dr["kd"],
        rdrive=dr["rd"],
        kp=ct["kp"],
        rdc=ct["rd"],
        fpt=ct["pretension"],
        kse=mu["kse"],
        rde=mu["rde"],
        a=mu["pe_a"],
        b=mu["pe_b"],
        L0=mu["rest_length"],
        dm=mu["free_mass"],
        P=arr(mu["insertions"]),
        H=arr(mu["origins"]),
        kind=tr["kind"],
        amp=tr.get("amplitude", 0.0),
        t0=tr["t_start"],
        rise=tr.get("rise", 1.0),
        dwell=tr.get("dwell", 0.0),
        fall=tr.get("fall", 1.0),
        rc=tr.get("radius", 0.0),
        rpm=tr.get("rpm", 0.0),
        t_end=sim["t_end"],
        save_dt=sim["save_dt"],
        g=arr(sim.get("gravity", [0, 0, 0])),
    )


def load(path: str, overrides: dict | None = None) -> RefParams:
    with open(path, "rb") as f:
        cfg = tomllib.load(f)
    for key, value in (overrides or {}).items():
        section, name = key.split(".")
        cfg[section][name] = value
    return params_from_dict(cfg)


# ---------------------------------------------------------------- desired motion
def _s7(x):
    x = min(max(x, 0.0), 1.0)
    s = 35 * x**4 - 84 * x**5 + 70 * x**6 - 20 * x**7
    ds = 140 * x**3 - 420 * x**4 + 420 * x**5 - 140 * x**6
    return s, ds


def desired(t: float, P: RefParams):
    """(angle, tip position, tip velocity) of the commanded motion."""
    if P.kind == "circumduction":
        w = 2 * math.pi * P.rpm / 60.0
        if t <= P.t0:
            return 0.0, np.array([0.0, P.l, 0.0]), np.zeros(3)
        th = w * (t - P.t0)
        pos = np.array([P.rc * math.cos(th) - P.rc, P.l, -P.rc * math.sin(th)])
        vel = np.array([-P.rc * math.sin(th) * w, 0.0, -P.rc * math.cos(th) * w])
        return th, pos, vel
    s1, d1 = _s7((t - P.t0) / P.rise)
    s2, d2 = _s7((t - P.t0 - P.rise - P.dwell) / P.fall)
    th = P.amp * (s1 - s2)
    thd = P.amp * (d1 / P.rise - d2 / P.fall)
    c, s = math.cos(th), math.sin(th)
    if P.kind == "flexion":
        return th, P.l * np.array([-s, c, 0.0]), P.l * thd * np.array([-c, -s, 0.0])
    if P.kind == "adduction":
        return th, P.l * np.array([0.0, c, -s]), P.l * thd * np.array([0.0, -s, -c])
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


class Model:
    def __init__(self, P: RefParams):
        self.P = P
        n = P.n
        self.n = n
        self.size = 42 + 3 + 4 * n
        self.c = np.array([0.0, P.l / 2, 0.0])
        ixx = P.m * (3 * P.r**2 + P.l**2) / 12.0
        self.Iinv = 1.0 / np.array([ixx, P.m * P.r**2 / 2.0, ixx])

    def y0(self):
        y = np.zeros(self.size)
        for off in (0, 21):
            y[off + 6 : off + 15] = np.eye(3).ravel()
            y[off + 15 : off + 18] = self.c
        return y

    def _body(self, y, off):
        p = y[off : off + 3]
        h = y[off + 3 : off + 6]
        R = y[off + 6 : off + 15].reshape((3, 3) + y.shape[1:])
        rc = y[off + 15 : off + 18]
        th = y[off + 18 : off + 21]
        wb = np.einsum("ji...,j...->i...", R, h) * self.Iinv.reshape((3,) + (1,) * (y.ndim - 1))
        w = np.einsum("ij...,j...->i...", R, wb)
        v = p / self.P.m
        return p, h, R, rc, th, w, wb, v

    def _at(self, R, rc, w, v, xb):
        """World position and velocity of body point xb (3,) -> (3, ...)."""
        arm = np.einsum("ij...,j->i...", R, xb - self.c)
        return rc + arm, v + _cross(w, arm), arm

    def _joint(self, R, rc, w, wb, v, th):
        P = self.P
        e = (slice(None),) + (None,) * (rc.ndim - 1)
        r0, v0, arm0 = self._at(R, rc, w, v, np.zeros(3))
        F = -P.kt[e] * r0 - P.rt[e] * v0
        tau = np.einsum("ij...,j...->i...", R, -P.kr[e] * th - P.rr[e] * wb)
        return F, _cross(arm0, F) + tau

    def rhs(self, t, y):
        P, n = self.P, self.n
        dy = np.zeros_like(y)
        e = (slice(None),) + (None,) * (y.ndim - 1)
        _, vd = desired(t, P)[1:]
        vd = vd[e]
        # virtual body
        _, _, Rv, rcv, thv, wv, wbv, vv = self._body(y, 0)
        tipv, vtipv, armt = self._at(Rv, rcv, wv, vv, np.array([0.0, P.l, 0.0]))
        qd = y[42:45]
        qd_dot = vd - vtipv
        Fd = P.kd * qd + P.rdrive * qd_dot
        Ft, Mt = self._joint(Rv, rcv, wv, wbv, vv, thv)
        dy[0:3] = Ft + Fd + P.m * P.g[e]
        dy[3:6] = Mt + _cross(armt, Fd)
        dy[6:15] = np.einsum("ik...,kj...->ij...", _skew(wv), Rv).reshape(dy[6:15].shape)
        dy[15:18] = vv
        dy[18:21] = wbv
        dy[42:45] = qd_dot
        # real body
        _, _, Rr, rcr, thr, wr, wbr, vr = self._body(y, 21)
        o = 45
        mtu = self.mtus(y)
        dy[o : o + n] = mtu["sdm"] - mtu["qpe_dot"] - mtu["sp"]
        dy[o + n : o + 2 * n] = mtu["qpe_dot"]
        dy[o + 2 * n : o + 3 * n] = mtu["f_cf"] - mtu["f_se"]
        dy[o + 3 * n : o + 4 * n] = mtu["eps_dot"]
        F = mtu["f_se"][:, None] * mtu["u"]  # (n, 3, ...)
        Fsum = F.sum(axis=0)
        Msum = sum(_cross(mtu["arm"][i], F[i]) for i in range(n))
        Ftr, Mtr = self._joint(Rr, rcr, wr, wbr, vr, thr)
        dy[21:24] = Ftr + Fsum + P.m * P.g[e]
        dy[24:27] = Mtr + Msum
        dy[27:36] = np.einsum("ik...,kj...->ij...", _skew(wr), Rr).reshape(dy[27:36].shape)
        dy[36:39] = vr
        dy[39:42] = wbr
        return dy

    def mtus(self, y):
        """Per-MTU quantities (leading axis: MTU) of state(s) y: pull directions u, lever
        arms, real and virtual shortening speeds, forces, q_PE rate, tendon lengths."""
        P, n = self.P, self.n
        e = (slice(None),) + (None,) * (y.ndim - 1)
        _, _, Rv, rcv, _, wv, _, vv = self._body(y, 0)
        _, _, Rr, rcr, _, wr, _, vr = self._body(y, 21)
        o = 45
        qse, qpe, pdm, eps = (y[o + k * n : o + (k + 1) * n] for k in range(4))
        out = {k: [] for k in ("u", "arm", "sp", "eps_dot", "f_cf", "f_se", "f_pe", "qpe_dot")}
        out.update(sdm=pdm / P.dm, length=[], virtual_length=[])
        for i in range(n):
            xb = P.P[i]
            Pi, vPi, armi = self._at(Rr, rcr, wr, vr, xb)
            Pvi, vPvi, _ = self._at(Rv, rcv, wv, vv, xb)
            d = P.H[i][e] - Pi
            dv = P.H[i][e] - Pvi
            length = np.sqrt(np.sum(d * d, axis=0))
            vlength = np.sqrt(np.sum(dv * dv, axis=0))
            u, uv = d / length, dv / vlength
            sp = np.sum(u * vPi, axis=0)
            edot = np.sum(uv * vPvi, axis=0) - sp
            Fse = P.kse * np.maximum(qse[i], 0.0)
            x = np.minimum(P.b * qpe[i] / P.L0, 30.0)
            Fpe = P.a * (np.exp(x) - 1.0)
            values = dict(
                u=u,
                arm=armi,
                sp=sp,
                eps_dot=edot,
                f_cf=np.maximum(0.0, P.kp * eps[i] + P.rdc * edot + P.fpt),
                f_se=Fse,
                f_pe=Fpe,
                qpe_dot=(Fse - Fpe) / P.rde,
                length=length,
                virtual_length=vlength,
            )
            for k, v in values.items():
                out[k].append(v)
        return {k: np.asarray(v) for k, v in out.items()}

    def outputs(self, ts, Y):
        """Named outputs on the grid: COM, tip, extensions, forces."""
        P, n = self.P, self.n
        o = 45
        out = {"t": ts, "virtual_com": Y[15:18].T, "real_com": Y[36:39].T}
        for name, off in (("virtual", 0), ("real", 21)):
            R = Y[off + 6 : off + 15].reshape(3, 3, -1)
            arm = np.einsum("ijk,j->ik", R, np.array([0.0, P.l / 2, 0.0]))
            out[f"{name}_tip"] = (Y[off + 15 : off + 18] + arm).T
            out[f"{name}_rot"] = np.moveaxis(R, -1, 0)
        out["q_se"] = Y[o : o + n].T
        out["q_pe"] = Y[o + n : o + 2 * n].T
        out["eps"] = Y[o + 3 * n : o + 4 * n].T
        mtu = self.mtus(Y)
        for name in ("f_se", "f_pe", "f_cf", "eps_dot"):
            out[name] = mtu[name].T
        out["f_de"] = out["f_se"] - out["f_pe"]
        out["tendon_length"] = mtu["length"].T
        out["virtual_tendon_length"] = mtu["virtual_length"].T
        return out


def _skew(w):
    z = np.zeros_like(w[0])
    return np.array([[z, -w[2], w[1]], [w[2], z, -w[0]], [-w[1], w[0], z]])


def simulate(P: RefParams, rtol=1e-9, atol=1e-12, method="Radau"):
    """Integrate from rest to t_end; returns a dict of named outputs on the save grid."""
    model = Model(P)
    ts = np.linspace(0.0, P.t_end, int(round(P.t_end / P.save_dt)) + 1)
    # Integrate piecewise across the jump of v_d that circumduction has at t_start.
    cuts = [0.0, P.t0, P.t_end] if P.kind == "circumduction" else [0.0, P.t_end]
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
        )
        if not sol.success:
            raise RuntimeError(sol.message)
        chunks.append(sol.y if last else sol.y[:, :-1])
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    out = model.outputs(ts, np.concatenate(chunks, axis=1))
    out["nfev"] = nfev
    return out
