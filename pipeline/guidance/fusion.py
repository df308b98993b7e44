"""Vision and RTK fused in one filter (spec section 5).

State ``x = [e, psi, b]``: the control point's offset from the RTK line (m,
left positive), the heading error against it (rad, left positive), and the
offset of the crop rows (or edge line) from the RTK line (m): the bias
between the line the planter was meant to follow and the rows it planted.
Vision measures ``e - b + psi x_a`` (its line, at the point ``x_a`` ahead
where it was anchored) and ``psi``, with noise that grows as its quality
(correlation or confidence index) falls; RTK measures ``e`` and, with a
heading, ``psi``, with GST's noise. Each measurement is gated by its
innovation (chi-square); a source rejected too often in a row is unhealthy.
Between measurements the state moves with the vehicle's speed and yaw rate.
All of it is pure: the state is a tuple passed in and returned.

Nothing non-finite gets in: a measurement (value, noise, anchor) with a NaN
or an infinity is rejected before the gate, counted as gated and in
``rejected_nonfinite``, and the gate is written ``not (d2 <= gate)`` so a NaN
innovation is a rejection too; motion inputs that are not finite are taken
as no motion. :func:`is_finite` tells the guide when a state went bad anyway
(it then starts again from the prior).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from drivers.detmath import SingularMatrix, chain, inv, matmul
from drivers.samples import all_finite
from pipeline.config.machine import FusionConfig
from pipeline.guidance.rtk import wrap

N = 3
BIG = 1e6


@dataclass(frozen=True)
class FilterState:
    x: tuple[float, float, float] = (0.0, 0.0, 0.0)
    p: tuple[float, ...] = (BIG, 0, 0, 0, BIG, 0, 0, 0, 0.01)
    t_ns: int | None = None
    initialised: bool = False
    gated_vision: int = 0
    gated_rtk: int = 0
    rejected_nonfinite: int = 0  # measurements or motion inputs refused as NaN/infinite
    resets: int = 0  # times the state went non-finite and was reset to the prior

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the covariance's usual name)
        return np.array(self.p).reshape(N, N)

    @property
    def bias_m(self) -> float:
        return self.x[2]

    @property
    def bias_sigma_m(self) -> float:
        return float(math.sqrt(max(self.P[2, 2], 0.0)))


def is_finite(s: FilterState) -> bool:
    """Every element of the state and its covariance is finite."""
    return bool(np.isfinite(s.x).all() and np.isfinite(s.p).all())


def initial(cfg: FusionConfig, bias_m: float = 0.0, bias_sigma_m: float | None = None
            ) -> FilterState:
    sb = cfg.bias_prior_m if bias_sigma_m is None else bias_sigma_m
    return FilterState(x=(0.0, 0.0, bias_m), p=(BIG, 0, 0, 0, BIG, 0, 0, 0, sb * sb))


def predict(s: FilterState, cfg: FusionConfig, now_ns: int, speed_mps: float,
            yaw_rate_rad_s: float, curvature_per_m: float) -> FilterState:
    """Move the state to ``now_ns`` with the vehicle's motion against the line."""
    if s.t_ns is None:
        return replace(s, t_ns=now_ns)
    dt = max(0.0, (now_ns - s.t_ns) / 1e9)
    e, psi, b = s.x
    if not all_finite(speed_mps, yaw_rate_rad_s, curvature_per_m):
        # unknown motion: none (the process noise still grows the covariance)
        s = replace(s, rejected_nonfinite=s.rejected_nonfinite + 1)
        speed_mps, yaw_rate_rad_s, curvature_per_m = 0.0, 0.0, 0.0
    v = speed_mps
    e2 = e + v * math.sin(psi) * dt
    psi2 = psi + (yaw_rate_rad_s - v * curvature_per_m) * dt
    F = np.array([[1.0, v * math.cos(psi) * dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    q = np.diag([(cfg.process_offset_mps ** 2) * dt,
                 (math.radians(cfg.process_heading_deg_s) ** 2) * dt,
                 (cfg.bias_walk_m_per_s ** 2) * dt])
    P = chain(F, s.P, F.T) + q  # not BLAS: the same bits on every CPU
    return replace(s, x=(e2, psi2, b), p=tuple(P.ravel().tolist()), t_ns=now_ns)


def update(s: FilterState, z: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float
           ) -> tuple[FilterState, bool, float]:
    """One measurement: (state, accepted, normalised innovation squared).

    A measurement that is not a finite number (value or noise: None and NaN
    alike), or a state that is not, is not accepted (d2 is infinite); neither is
    one whose innovation is not finite or fails the gate.
    """
    try:
        z, H, R = (np.asarray(a, dtype=float) for a in (z, H, R))
    except (TypeError, ValueError):
        return s, False, math.inf
    if not (np.isfinite(z).all() and np.isfinite(R).all() and np.isfinite(H).all()
            and is_finite(s)):
        return s, False, math.inf
    x = np.array(s.x)
    P = s.P
    nu = z - matmul(H, x)
    if H.shape[0] >= 2 and abs(H[1, 1]) > 0:
        nu[1] = wrap(float(nu[1]))
    S = chain(H, P, H.T) + R
    try:
        Si = inv(S)
    except SingularMatrix:
        return s, False, math.inf
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is inf: refused below
        d2 = float(matmul(matmul(nu, Si), nu))
    if not math.isfinite(d2) or (s.initialised and not d2 <= gate):
        return s, False, d2  # written so that a NaN is a rejection, never an accept
    K = chain(P, H.T, Si)
    x2 = x + matmul(K, nu)
    P2 = matmul(np.eye(N) - matmul(K, H), P)
    P2 = 0.5 * (P2 + P2.T)
    return replace(s, x=(float(x2[0]), float(x2[1]), float(x2[2])),
                   p=tuple(P2.ravel().tolist()), initialised=True), True, d2


def vision_sigma(cfg: FusionConfig, quality: float) -> float:
    """Vision's offset noise: ``sigma`` at quality 1, growing without bound toward
    ``vision_quality_floor``."""
    q = (quality - cfg.vision_quality_floor) / (1.0 - cfg.vision_quality_floor)
    return math.inf if q <= 0 else cfg.vision_sigma_m / q


def measure_vision(s: FilterState, cfg: FusionConfig, offset_m: float, heading_rad: float | None,
                   quality: float, x_anchor_m: float = 0.0) -> tuple[FilterState, bool]:
    """Vision's offset of the control point from the rows (m, left positive),
    measured ``x_anchor_m`` ahead along the vehicle's axis (so it reads
    ``e - b + psi * x_anchor_m``), and its heading error (rad)."""
    if not all_finite(offset_m, heading_rad, quality, x_anchor_m):
        return replace(s, gated_vision=s.gated_vision + 1,
                       rejected_nonfinite=s.rejected_nonfinite + 1), False
    sig = vision_sigma(cfg, quality)
    if not math.isfinite(sig):
        return s, False  # below the quality floor: no measurement, not a disagreement
    xa = x_anchor_m
    if heading_rad is None:
        z, H = np.array([offset_m]), np.array([[1.0, xa, -1.0]])
        R = np.array([[sig * sig]])
        gate = cfg.gate_chi2 / 2
    else:
        sh = math.radians(cfg.vision_heading_sigma_deg) * (sig / cfg.vision_sigma_m)
        z = np.array([offset_m, heading_rad])
        H = np.array([[1.0, xa, -1.0], [0.0, 1.0, 0.0]])
        R = np.diag([sig * sig, sh * sh])
        gate = cfg.gate_chi2
    s2, ok, _ = update(s, z, H, R, gate)
    return replace(s2, gated_vision=0 if ok else s.gated_vision + 1), ok


def measure_rtk(s: FilterState, cfg: FusionConfig, offset_m: float, heading_rad: float | None,
                sigma_m: float) -> tuple[FilterState, bool]:
    if not all_finite(offset_m, heading_rad, sigma_m):
        return replace(s, gated_rtk=s.gated_rtk + 1,
                       rejected_nonfinite=s.rejected_nonfinite + 1), False
    sig = max(sigma_m, cfg.rtk_sigma_min_m)
    if heading_rad is None:
        z, H = np.array([offset_m]), np.array([[1.0, 0.0, 0.0]])
        R = np.array([[sig * sig]])
        gate = cfg.gate_chi2 / 2
    else:
        sh = math.radians(cfg.rtk_heading_sigma_deg)
        z = np.array([offset_m, heading_rad])
        H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        R = np.diag([sig * sig, sh * sh])
        gate = cfg.gate_chi2
    s2, ok, _ = update(s, z, H, R, gate)
    return replace(s2, gated_rtk=0 if ok else s.gated_rtk + 1), ok
