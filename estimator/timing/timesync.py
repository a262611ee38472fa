"""Clock offset and joint-state latency, estimated from motion.

Signs (one convention everywhere in slamcal):

- ``time_offset`` [s] = device clock minus robot clock (calib.yaml, CONTRACT.md):
  a robot stamp ``u`` (joints, odometry, /mount/pose) is device time
  ``u + time_offset``. The simulator's ``SimOptions.clock_offset`` (and
  ``slamcal simulate --clock-offset``) is robot minus device:
  ``time_offset = -clock_offset``.
- ``joint_latency`` [s]: a joint state stamped ``u`` reports the joints of
  robot time ``u - joint_latency`` (the simulator's ``lag``, same sign).
- Internally a robot stream's *shift* is what is added to its stamps to put
  them on the device clock: ``time_offset`` for odometry and /mount/pose,
  ``time_offset - joint_latency`` for joint states
  (``estimator.io.session.align`` applies exactly these).

Method (offline: ``estimate_timing``; on buffers, for the daemon:
``estimate_time_offset``, ``refine_time_offset``, ``refine_timing``):

1. Coarse, no guess: the angular speed |omega(t)| of the device and of the
   mount is the same whatever X is (frame-invariant). Both are sampled on
   uniform grids of their own clocks (50 Hz) and cross-correlated by FFT,
   normalised over each lag's overlap (masked), over +-``time.max_offset``.
   Peaks are ranked by that correlation weighted by how much of both
   signals the overlap holds (a repetitive motion matches itself one period
   off over part of the session only); the best few, refined by a parabola,
   are candidates, with the configured offset itself.
2. Fine: for short motion pairs (device samples 0.2, 0.5 and 1 s apart) the
   rotation part of the hand-eye residual, ``Log(dR_dev^-1 R_X^-1 dR_mount
   R_X)``, is minimised over R_X (one per 20 s: trackers' orientations
   wander by a degree or so, straps slip) and the shift(s) by robust (Huber)
   Gauss-Newton, the robot side interpolated at the shifted stamps. Short
   pairs keep tracker drift out. Of the candidates, the one with the lowest
   Huber cost over all device pairs (pairs the robot cannot answer cost the
   threshold) wins. Its std is a sandwich over one-second blocks of
   residuals (pairs that share samples, slow tracker errors).
3. Joints vs odometry: with a URDF the mount turns by odometry and joints;
   when both turn, their shifts are separate parameters (clock offset and
   joint latency both observed). With the base still (or no /odom) only the
   joint stream's shift (offset - latency) is seen: it is split by the bag's
   own hint (the median of log time minus header stamp per topic: a
   recorder's clock against each sender's, good to the transport delay), and
   a joint shift more than ``time.max_joint_latency`` from that is taken for
   a clock offset. Two plain trajectories have one shift: the offset.
4. Weak evidence: a correlation below ``time.min_correlation``, too little
   rotation, or a refined std above ``time.max_std`` keeps the configured
   value (default 0: synchronised) and says why (calib.yaml ``time_sync.reason``).

calib.yaml (``Timing.as_extra``): ``time_offset``, ``time_offset_std``,
``joint_latency``, ``joint_latency_std`` (std null: not measured from the
motion), and ``time_sync``: where each value came from (``motion``,
``log_times``, ``config``), the coarse correlation and candidates, the median
rotation residual of the fine pairs [rad], and their R_X alone
(``short_pair_rotation_xyzw``, a diagnostic).

Apart from ``apply_calibration_timing``, nothing here reads files:
``estimate_timing`` takes ``estimator.io.session.SessionStreams``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.core.events import Event
from estimator.config import Config, TimeConfig

if TYPE_CHECKING:
    from estimator.core.calibration import Calibration
    from estimator.core.kinematics import RobotModel
    from estimator.core.samples import Samples
    from estimator.io.session import SessionStreams

log = logging.getLogger(__name__)

COARSE_STEP = 0.02  # s, grid of the rotation-speed signals
COARSE_HALF_WINDOW = 0.05  # s: speed = angle over +-this
PAIR_SPANS = (0.2, 0.5, 1.0)  # s between the two samples of a fine motion pair
MAX_PAIRS_PER_SPAN = 3000
MIN_PAIR_ROTATION = 0.01  # rad: a pair turning less carries almost no timing information
DERIVATIVE_STEP = 0.05  # s, central difference along a shift: longer than a robot sample interval, so that
# the slope is not the robot noise at the pair's own samples (errors in variables would bias the shift)
BLOCK = 1.0  # s, residual blocks of the sandwich covariance
ROTATION_BLOCK = 20.0  # s: R_X may differ between such stretches (a tracker's slow orientation error)
MAX_CANDIDATES = 5
SHIFT_PRIOR_SIGMA = 30.0  # s: a very weak pull to the start that keeps unseen shifts defined
MIN_OVERLAP = 5.0  # s: lags with less common time are not considered


# --------------------------------------------------------------------------- quaternions (xyzw)
# Batched Hamilton products in numpy: scipy's Rotation products cost ~1 ms per
# batch here, and the fine search makes thousands of them.


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (..., 4) xyzw (broadcasting)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def qconj(q: np.ndarray) -> np.ndarray:
    """The inverse of unit quaternions (..., 4) xyzw."""
    return np.asarray(q) * np.array([-1.0, -1.0, -1.0, 1.0])


def qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of unit quaternions (..., 4) xyzw (angle <= pi)."""
    q = np.asarray(q)
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    w = q[..., 3:4]
    angle = 2.0 * np.arctan2(n, w)
    scale = np.where(n > 1e-12, angle / np.maximum(n, 1e-300), 2.0 / np.maximum(w, 1e-300))
    return v * scale


def qexp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) xyzw of rotation vectors (..., 3) [rad]."""
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    return np.concatenate([rotvec * k, np.cos(half)], axis=-1)


def qangle(q: np.ndarray) -> np.ndarray:
    """Rotation angles [rad] of unit quaternions (..., 4) xyzw."""
    q = np.asarray(q)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class OffsetEstimate:
    """One rotation stream against another: the offset and how well the data tell it.

    Attributes:
        time_offset: device clock minus robot clock [s] (the configured value when not ``accepted``).
        std: 1 sigma [s]; None when the data did not determine it.
        accepted: the data determined the offset (strong correlation, small std).
        correlation: the normalised rotation-speed correlation at the coarse peak.
        rotation_residual: median rotation residual of the fine motion pairs at the answer [rad].
        reason: why not accepted (empty when accepted).
        candidates: the coarse candidates tried, (time_offset, correlation).
    """

    time_offset: float
    std: float | None
    accepted: bool
    correlation: float = float("nan")
    rotation_residual: float = float("nan")
    reason: str = ""
    candidates: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Timing:
    """How the robot streams are put on the device clock, and where each value came from.

    Attributes:
        time_offset: device clock minus robot clock [s].
        time_offset_std: 1 sigma [s]; None when not estimated.
        joint_latency: joint states lag the joints [s].
        joint_latency_std: 1 sigma [s]; None when not estimated.
        time_offset_source: ``motion`` (estimated from the motion), ``log_times``
            (the bag's receive times; the motion could not tell), ``config``
            (kept: the configured value).
        joint_latency_source: ``motion``, ``config``, or ``none`` (no joint stream).
        details: diagnostics written under ``time_sync`` in calib.yaml.
    """

    time_offset: float = 0.0
    time_offset_std: float | None = None
    joint_latency: float = 0.0
    joint_latency_std: float | None = None
    time_offset_source: str = "config"
    joint_latency_source: str = "config"
    details: dict[str, Any] = field(default_factory=dict)

    def as_extra(self) -> dict[str, Any]:
        """The calib.yaml keys (``Calibration.extra``)."""
        out: dict[str, Any] = {"time_offset": float(self.time_offset), "time_offset_std": _opt(self.time_offset_std)}
        if self.joint_latency_source != "none":
            out["joint_latency"] = float(self.joint_latency)
            out["joint_latency_std"] = _opt(self.joint_latency_std)
        out["time_sync"] = {"time_offset_source": self.time_offset_source,
                            "joint_latency_source": self.joint_latency_source, **self.details}
        return out

    def summary(self) -> str:
        """One line for the CLI."""
        def pm(std: float | None) -> str:
            return f" +- {std * 1e3:.2g} ms" if std is not None else ""

        line = (f"time offset (device - robot clock): {self.time_offset:+.4f} s{pm(self.time_offset_std)}"
                f" ({self.time_offset_source})")
        if self.joint_latency_source != "none":
            line += f"; joint latency: {self.joint_latency:+.4f} s{pm(self.joint_latency_std)} ({self.joint_latency_source})"
        corr = self.details.get("correlation")
        if corr is not None:
            line += f"; rotation-speed correlation {corr:.2f}"
        return line


def _opt(v: float | None) -> float | None:
    return None if v is None else float(v)


def timing_from_calibration(calibration: Calibration | dict[str, Any]) -> Timing:
    """The timing a calib.yaml holds (``time_offset``, ``joint_latency``; 0 when absent)."""
    extra = getattr(calibration, "extra", calibration) or {}
    sync = extra.get("time_sync") or {}
    return Timing(
        time_offset=float(extra.get("time_offset") or 0.0),
        time_offset_std=extra.get("time_offset_std"),
        joint_latency=float(extra.get("joint_latency") or 0.0),
        joint_latency_std=extra.get("joint_latency_std"),
        time_offset_source=str(sync.get("time_offset_source", "config")),
        joint_latency_source=str(sync.get("joint_latency_source", "config")),
    )


def apply_calibration_timing(session: str | Path | SessionStreams, config: Config,
                             calibration: Calibration | dict[str, Any], robot: RobotModel | None = None) -> Samples:
    """Samples of a session aligned with the clock offset and joint latency of a calibration.

    Args:
        session: a session path (bag) or ``estimator.io.session.SessionStreams``.
        config: the slamcal config.
        calibration: an ``estimator.io.calibfile.Calibration`` (or its ``extra`` dict).
        robot: the kinematics (built from the config when None).

    Returns:
        ``estimator.core.samples.Samples`` on the device clock.
    """
    from estimator.io.session import SessionStreams, align, read_streams

    streams = session if isinstance(session, SessionStreams) else read_streams(Path(session), config, robot)
    timing = timing_from_calibration(calibration)
    return align(streams, config, timing.time_offset, timing.joint_latency)


# --------------------------------------------------------------------------- rotation tracks


@dataclass
class RotationTrack:
    """The orientation of one body over time, on one clock.

    Attributes:
        stamps: (N,) strictly increasing [s].
        quat_xyzw: (N, 4) unit quaternions (parent_R_body).
        breaks: (N,) True where a sample starts a new piece (gap, relocalization): no
            interpolation across the interval before it.
        max_gap: [s] no interpolation across a longer interval.
    """

    stamps: np.ndarray
    quat_xyzw: np.ndarray
    breaks: np.ndarray | None = None
    max_gap: float = 0.5

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=float)
        q = np.asarray(self.quat_xyzw, dtype=float).reshape(-1, 4)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        # Consecutive quaternions on one hemisphere (the shorter way between neighbours).
        if len(q) > 1:
            dots = np.einsum("ij,ij->i", q[1:], q[:-1])
            sign = np.ones(len(q))
            sign[1:] = np.cumprod(np.where(dots < 0, -1.0, 1.0))
            q = q * sign[:, None]
        self.quat_xyzw = q
        if self.breaks is None:
            self.breaks = np.zeros(len(self.stamps), dtype=bool)
        self.breaks = np.asarray(self.breaks, dtype=bool)
        bad = np.zeros(len(self.stamps), dtype=bool)  # bad[k]: interval (k-1, k) not to be crossed
        if len(self.stamps) > 1:
            bad[1:] = (np.diff(self.stamps) > self.max_gap) | self.breaks[1:]
        self.bad = bad

    @property
    def span(self) -> tuple[float, float]:
        return float(self.stamps[0]), float(self.stamps[-1])

    def subset(self, mask: np.ndarray) -> RotationTrack:
        """The samples where ``mask`` holds (a dropped stretch is a break)."""
        idx = np.flatnonzero(mask)
        breaks = self.breaks[idx].copy()
        if len(idx) > 1:
            breaks[1:] |= np.diff(idx) > 1
        return RotationTrack(self.stamps[idx], self.quat_xyzw[idx], breaks, self.max_gap)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Quaternions (len(t), 4) at times ``t`` (slerp between neighbours) and which are valid."""
        t = np.asarray(t, dtype=float)
        st = self.stamps
        if len(st) < 2:
            return np.tile(self.quat_xyzw[:1], (len(t), 1)), np.abs(t - st[0]) < 1e-12
        valid = (t >= st[0]) & (t <= st[-1])
        hi = np.clip(np.searchsorted(st, t, side="right"), 1, len(st) - 1)
        lo = hi - 1
        valid &= ~self.bad[hi]
        frac = np.clip((t - st[lo]) / np.maximum(st[hi] - st[lo], 1e-12), 0.0, 1.0)
        q0 = self.quat_xyzw[lo]
        q1 = self.quat_xyzw[hi]
        dot = np.clip(np.einsum("ij,ij->i", q0, q1), -1.0, 1.0)
        theta = np.arccos(dot)
        s = np.sin(theta)
        small = s < 1e-9
        s_safe = np.where(small, 1.0, s)
        w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * theta) / s_safe)
        w1 = np.where(small, frac, np.sin(frac * theta) / s_safe)
        q = w0[:, None] * q0 + w1[:, None] * q1
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return q, valid


class RobotSide:
    """odom_R_mount at device times as the product of robot tracks, each with its own shift.

    ``tracks`` are composed left to right (odometry, then the kinematics);
    track k is sampled at ``t - shift_k`` (its stamps + shift_k = device time).
    """

    def __init__(self, tracks: list[RotationTrack], names: list[str]) -> None:
        self.tracks = tracks
        self.names = names

    def at(self, t: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """odom_R_mount quaternions (len(t), 4) at device times ``t`` and which are valid."""
        q = None
        valid = np.ones(len(t), dtype=bool)
        for track, s in zip(self.tracks, shifts):
            qk, vk = track.sample(t - s)
            q = qk if q is None else qmul(q, qk)
            valid &= vk
        return q, valid

    def own_clock_grid(self, step: float) -> np.ndarray:
        """A uniform grid [s] over the tracks' common span on the robot clock (empty if too short)."""
        lo = max(tr.span[0] for tr in self.tracks)
        hi = min(tr.span[1] for tr in self.tracks)
        if hi - lo < 4 * step:
            return np.zeros(0)
        return np.arange(lo, hi, step)


def track_from_quats(stamps: np.ndarray, quat_xyzw: np.ndarray, max_gap: float = 0.5,
                     breaks: np.ndarray | None = None) -> RotationTrack:
    """A rotation track from stamps (N,) [s] and quaternions (N, 4) xyzw, sorted and de-duplicated."""
    stamps = np.asarray(stamps, dtype=float)
    quat_xyzw = np.asarray(quat_xyzw, dtype=float).reshape(-1, 4)
    order = np.argsort(stamps, kind="stable")
    stamps, quat_xyzw = stamps[order], quat_xyzw[order]
    keep = np.ones(len(stamps), dtype=bool)
    keep[1:] = np.diff(stamps) > 0
    b = None if breaks is None else np.asarray(breaks, dtype=bool)[order][keep]
    return RotationTrack(stamps[keep], quat_xyzw[keep], b, max_gap)


# --------------------------------------------------------------------------- coarse search


def rotation_speed(track: RotationTrack | RobotSide, grid: np.ndarray, half: float = COARSE_HALF_WINDOW,
                   shifts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """|omega| [rad/s] on a grid (the angle turned over +-half, over 2 half), and validity."""
    if isinstance(track, RobotSide):
        shifts = np.zeros(len(track.tracks)) if shifts is None else shifts
        Ra, va = track.at(grid - half, shifts)
        Rb, vb = track.at(grid + half, shifts)
    else:
        Ra, va = track.sample(grid - half)
        Rb, vb = track.sample(grid + half)
    speed = qangle(qmul(qconj(Ra), Rb)) / (2.0 * half)
    return speed, va & vb


def _xcorr(a: np.ndarray, b: np.ndarray, nfft: int) -> np.ndarray:
    """sum_i a[i] b[i + L] for L = -(len(a)-1) .. len(b)-1."""
    fa = np.fft.rfft(a, nfft)
    fb = np.fft.rfft(b, nfft)
    c = np.fft.irfft(np.conj(fa) * fb, nfft)
    return np.concatenate([c[nfft - (len(a) - 1):], c[: len(b)]])


def correlate_speeds(dev: np.ndarray, dev_valid: np.ndarray, rob: np.ndarray, rob_valid: np.ndarray,
                     min_overlap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised (Pearson) correlation of two masked signals at every lag, by FFT.

    Returns:
        lags L (robot index = device index + L); the correlation over each
        lag's overlap (NaN where the overlap is shorter than ``min_overlap``
        samples or flat); and a score that also weighs how much of each
        signal's variation the overlap holds (correlation times the square
        root of both fractions): with repetitive motion, the lag that explains
        the most of both signals wins over one that merely matches a part.
    """
    mx = dev_valid.astype(float)
    my = rob_valid.astype(float)
    # Centre first: the sums stay small and the FFT round-off with them.
    x = np.where(dev_valid, dev - (dev[dev_valid].mean() if dev_valid.any() else 0.0), 0.0)
    y = np.where(rob_valid, rob - (rob[rob_valid].mean() if rob_valid.any() else 0.0), 0.0)
    nfft = 1
    while nfft < len(x) + len(y):
        nfft *= 2
    n = _xcorr(mx, my, nfft)
    sx = _xcorr(x, my, nfft)
    sy = _xcorr(mx, y, nfft)
    sxx = _xcorr(x * x, my, nfft)
    syy = _xcorr(mx, y * y, nfft)
    sxy = _xcorr(x, y, nfft)
    lags = np.arange(-(len(x) - 1), len(y))
    ex = max(float(np.sum(x * x)), 1e-30)
    ey = max(float(np.sum(y * y)), 1e-30)
    with np.errstate(invalid="ignore", divide="ignore"):
        n_safe = np.maximum(n, 1.0)
        cov = sxy - sx * sy / n_safe
        vx = sxx - sx * sx / n_safe
        vy = syy - sy * sy / n_safe
        corr = cov / np.sqrt(np.maximum(vx, 0.0) * np.maximum(vy, 0.0))
        score = corr * np.sqrt(np.clip(sxx / ex, 0.0, 1.0) * np.clip(syy / ey, 0.0, 1.0))
    bad = (n < min_overlap - 0.5) | (vx <= 1e-9 * ex) | (vy <= 1e-9 * ey) | ~np.isfinite(corr)
    corr[bad] = np.nan
    score[bad] = np.nan
    return lags, corr, score


def coarse_offsets(device: RotationTrack, robot: RobotSide | RotationTrack, max_offset: float,
                   step: float = COARSE_STEP, max_candidates: int = MAX_CANDIDATES,
                   min_overlap: float | None = None) -> list[tuple[float, float]]:
    """Candidate time offsets (device minus robot clock) [s] with their correlation, best first.

    Rotation speeds of both sides on uniform grids of their own clocks,
    normalised cross-correlation over every lag whose overlap is at least
    ``min_overlap`` seconds (default: half the shorter stream, at least
    MIN_OVERLAP), within +-``max_offset``; local maxima of the overlap-weighted
    score (``correlate_speeds``) within 70 % of the best, each refined by a
    parabola, ranked by that score. The correlation returned is the plain one.
    """
    side = robot if isinstance(robot, RobotSide) else RobotSide([robot], ["robot"])
    d0, d1 = device.span
    if d1 - d0 < 4 * step:
        return []
    dgrid = np.arange(d0, d1, step)
    dspeed, dvalid = rotation_speed(device, dgrid)
    rgrid = side.own_clock_grid(step)
    if len(rgrid) < 4:
        return []
    rspeed, rvalid = rotation_speed(side, rgrid)
    if dvalid.sum() < 4 or rvalid.sum() < 4:
        return []
    if min_overlap is None:
        shorter = min(dvalid.sum(), rvalid.sum()) * step
        min_overlap = max(min(MIN_OVERLAP, shorter), 0.5 * shorter)
    lags, corr, score = correlate_speeds(dspeed, dvalid, rspeed, rvalid, int(round(min_overlap / step)))
    offsets = dgrid[0] - rgrid[0] - lags * step  # device - robot for each lag
    score[np.abs(offsets) > max_offset] = np.nan
    if not np.any(np.isfinite(score)):
        return []
    c = np.where(np.isfinite(score), score, -np.inf)
    best = float(np.max(c))
    if best <= 0:
        return []
    w = max(1, int(round(0.25 / step)))
    padded = np.concatenate([np.full(w, -np.inf), c, np.full(w, -np.inf)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1)
    is_peak = (c >= windows.max(axis=1)) & (c >= 0.7 * best)
    peaks = np.flatnonzero(is_peak)
    peaks = peaks[np.argsort(-c[peaks])][:max_candidates]
    out = []
    for k in peaks:
        delta = 0.0
        if 0 < k < len(c) - 1 and np.isfinite(c[k - 1]) and np.isfinite(c[k + 1]):
            den = c[k - 1] - 2 * c[k] + c[k + 1]
            if den < 0:
                delta = float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / den, -0.5, 0.5))
        out.append((float(offsets[k] - delta * step), float(corr[k])))
    return out


# --------------------------------------------------------------------------- fine refinement


@dataclass
class _Pairs:
    a: np.ndarray  # device sample indices
    b: np.ndarray
    dB: np.ndarray  # (P, 4) device_a_R_device_b, quaternions xyzw


def _device_pairs(device: RotationTrack, spans: tuple[float, ...] = PAIR_SPANS,
                  max_per_span: int = MAX_PAIRS_PER_SPAN) -> _Pairs:
    """Device sample pairs about ``span`` apart, not across a gap or relocalization, and turning."""
    st = device.stamps
    piece = np.cumsum(device.bad)  # same piece: no bad interval between
    A, B = [], []
    for span in spans:
        b = np.searchsorted(st, st + span, side="left")
        ok = b < len(st)
        a = np.flatnonzero(ok)
        b = b[ok]
        good = (st[b] - st[a] <= 1.25 * span) & (piece[b] == piece[a])
        a, b = a[good], b[good]
        if len(a) > max_per_span:
            keep = np.unique(np.linspace(0, len(a) - 1, max_per_span).round().astype(int))
            a, b = a[keep], b[keep]
        A.append(a)
        B.append(b)
    a = np.concatenate(A) if A else np.zeros(0, int)
    b = np.concatenate(B) if B else np.zeros(0, int)
    dB = qmul(qconj(device.quat_xyzw[a]), device.quat_xyzw[b])
    turning = qangle(dB) >= MIN_PAIR_ROTATION
    return _Pairs(a[turning], b[turning], dB[turning])


def _kabsch(mount_vecs: np.ndarray, device_vecs: np.ndarray) -> np.ndarray | None:
    """R with mount_vecs ~ R device_vecs (rotation axes of the same motions), or None without rotation.

    When every motion turns about one axis (a base turning in place), R is
    one of the rotations that align that axis: any of them times the
    motions alike, which is all the timing needs.
    """
    if len(mount_vecs) < 3:
        return None
    H = device_vecs.T @ mount_vecs
    U, S, Vt = np.linalg.svd(H)
    if S[0] < 1e-12:
        return None
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Rotation.from_matrix(Vt.T @ D @ U.T).as_quat()


@dataclass
class _Fit:
    shifts: np.ndarray
    R_X: np.ndarray  # (B, 4) mount_R_device per rotation block, xyzw
    cov: np.ndarray  # over the free shift parameters
    median: float  # median |r| [rad]
    valid_pairs: int
    converged: bool

    @property
    def mean_R_X(self) -> np.ndarray:
        """One mount_R_device (xyzw) for the whole session: the normalised mean over the blocks."""
        q = self.R_X * np.where(self.R_X @ self.R_X[0] < 0, -1.0, 1.0)[:, None]
        m = q.mean(axis=0)
        return m / np.linalg.norm(m)


def _rotation_blocks(mid: np.ndarray, length: float = ROTATION_BLOCK, min_pairs: int = 60) -> np.ndarray:
    """Block number per pair: ``length``-second stretches, each with at least ``min_pairs`` pairs."""
    if len(mid) == 0:
        return np.zeros(0, dtype=int)
    raw = np.floor((mid - mid.min()) / length).astype(int)
    counts = np.bincount(raw)
    label = np.zeros(len(counts), dtype=int)
    current, filled = 0, 0
    for k, n in enumerate(counts):
        if filled >= min_pairs and n > 0:
            current += 1
            filled = 0
        label[k] = current
        filled += n
    if filled < min_pairs and current > 0:
        label[label == current] = current - 1  # a short last block joins the one before
    return label[raw]


class _Problem:
    """Rotation hand-eye residuals of short device pairs against the robot side at shifted stamps.

    R_X has one value per ROTATION_BLOCK seconds: a tracker's orientation
    wanders by a degree or two over minutes (VIO), a strap slips, and one
    R_X for all would leave residuals that a wrong shift can match as well.
    """

    def __init__(self, device: RotationTrack, robot: RobotSide, pairs: _Pairs) -> None:
        self.device = device
        self.robot = robot
        self.pairs = pairs
        self.ta = device.stamps[pairs.a]
        self.tb = device.stamps[pairs.b]
        self.mid = 0.5 * (self.ta + self.tb)
        self.block = _rotation_blocks(self.mid)
        self.n_blocks = int(self.block.max()) + 1 if len(self.block) else 1

    def chords(self, shifts: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Robot motions mount_a_R_mount_b (quaternions) of the pairs at the shifts, and which are valid."""
        ta, tb = (self.ta, self.tb) if mask is None else (self.ta[mask], self.tb[mask])
        Ra, va = self.robot.at(ta, shifts)
        Rb, vb = self.robot.at(tb, shifts)
        return qmul(qconj(Ra), Rb), va & vb

    @staticmethod
    def _residual(dA: np.ndarray, dB: np.ndarray, R_X: np.ndarray) -> np.ndarray:
        """Log(dB^-1 R_X^-1 dA R_X), (P, 3) [rad]: zero when A X = X B holds for the rotations."""
        return qlog(qmul(qconj(dB), qmul(qconj(R_X), qmul(dA, R_X))))

    def residuals(self, shifts: np.ndarray, R_X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Residuals (P', 3) of the pairs in ``mask``; R_X (B, 4) per block."""
        dA, _ = self.chords(shifts, mask)
        return self._residual(dA, self.pairs.dB[mask], R_X[self.block[mask]])

    def initial_R_X(self, shifts: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
        dA, _ = self.chords(shifts, mask)
        q = _kabsch(qlog(dA), qlog(self.pairs.dB[mask]))
        return None if q is None else np.tile(q, (self.n_blocks, 1))

    def fit(self, shifts0: np.ndarray, S: np.ndarray, iterations: int = 12, R_X0: np.ndarray | None = None,
            restarts: int = 4) -> _Fit | None:
        """Robust Gauss-Newton over R_X (3 per block) and p (shifts = shifts0 + S p).

        Returns None when too few pairs lie inside the robot streams or the
        device does not turn.
        """
        n_p = S.shape[1]
        B = self.n_blocks
        n_x = 3 * B
        # The pairs the robot side answers, with a margin for the shift to move.
        margin = 0.3
        ok = np.ones(len(self.ta), dtype=bool)
        for d in (-margin, 0.0, margin):
            _, v = self.chords(shifts0 + S @ np.full(n_p, d))
            ok &= v
        if ok.sum() < 20:
            return None
        R_X = R_X0.copy() if R_X0 is not None else self.initial_R_X(shifts0, ok)
        if R_X is None:
            return None
        blk = self.block[ok]
        dB = self.pairs.dB[ok]
        p = np.zeros(n_p)
        converged = False
        for _ in range(iterations):
            shifts = shifts0 + S @ p
            dA, _ = self.chords(shifts, ok)
            Rk = R_X[blk]
            r = self._residual(dA, dB, Rk)
            # d r / d delta of the pair's own block (R_X <- R_X Exp(delta)), numerically: no interpolation.
            Jx = np.zeros((len(r), 3, 3))
            h = 1e-6
            for k in range(3):
                e = np.zeros(3)
                e[k] = h
                Jx[:, :, k] = (self._residual(dA, dB, qmul(Rk, qexp(e)))
                               - self._residual(dA, dB, qmul(Rk, qexp(-e)))) / (2 * h)
            Jp = np.zeros((len(r), 3, n_p))
            for k in range(n_p):
                dp = np.zeros(n_p)
                dp[k] = DERIVATIVE_STEP
                rp = self.residuals(shifts0 + S @ (p + dp), R_X, ok)
                rm = self.residuals(shifts0 + S @ (p - dp), R_X, ok)
                Jp[:, :, k] = (rp - rm) / (2 * DERIVATIVE_STEP)
            norm = np.linalg.norm(r, axis=1)
            med = float(np.median(norm))
            w = _huber_weights(norm, med)
            H, g = self._normal_equations(Jx, Jp, r, w, blk, n_p)
            sigma2 = max(med, 1e-6) ** 2
            # A very weak prior on the shifts keeps an unseen one defined (it stays where it started).
            H[n_x:, n_x:] += np.eye(n_p) * sigma2 / SHIFT_PRIOR_SIGMA**2
            g[n_x:] += p * sigma2 / SHIFT_PRIOR_SIGMA**2
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                return None
            dp_step = np.clip(step[n_x:], -margin, margin)
            R_X = qmul(R_X, qexp(step[:n_x].reshape(B, 3)))
            p = p + dp_step
            if np.max(np.abs(dp_step), initial=0.0) < 1e-6 and np.max(np.abs(step[:n_x])) < 1e-9:
                converged = True
                break
            if np.max(np.abs(p), initial=0.0) > margin and restarts > 0:
                # The answer left the pairs chosen for it: start again from there.
                return self.fit(shifts0 + S @ p, S, iterations, R_X, restarts - 1)
        shifts = shifts0 + S @ p
        r = self.residuals(shifts, R_X, ok)
        norm = np.linalg.norm(r, axis=1)
        med = float(np.median(norm))
        w = _huber_weights(norm, med)
        cov = self._sandwich(Jx, Jp, r, w, ok, blk, n_p)
        return _Fit(shifts, R_X, cov, med, int(ok.sum()), converged)

    def _normal_equations(self, Jx: np.ndarray, Jp: np.ndarray, r: np.ndarray, w: np.ndarray, blk: np.ndarray,
                          n_p: int) -> tuple[np.ndarray, np.ndarray]:
        """H and g over [delta_0 .. delta_B-1, p] (each pair touches its block's delta and p)."""
        B = self.n_blocks
        n_x = 3 * B
        H = np.zeros((n_x + n_p, n_x + n_p))
        g = np.zeros(n_x + n_p)
        xx = np.einsum("n,nik,nil->nkl", w, Jx, Jx)
        xp = np.einsum("n,nik,nil->nkl", w, Jx, Jp)
        gx = np.einsum("n,nik,ni->nk", w, Jx, r)
        for b in range(B):
            m = blk == b
            sl = slice(3 * b, 3 * b + 3)
            H[sl, sl] = xx[m].sum(axis=0)
            H[sl, n_x:] = xp[m].sum(axis=0)
            H[n_x:, sl] = H[sl, n_x:].T
            g[sl] = gx[m].sum(axis=0)
            # Motion about one axis leaves R_X free about it: a tiny damping keeps the step defined.
            H[sl, sl] += np.eye(3) * 1e-9 * max(np.trace(H[sl, sl]), 1e-12) + np.eye(3) * 1e-12
        H[n_x:, n_x:] = np.einsum("n,nik,nil->kl", w, Jp, Jp)
        g[n_x:] = np.einsum("n,nik,ni->k", w, Jp, r)
        return H, g

    def _sandwich(self, Jx: np.ndarray, Jp: np.ndarray, r: np.ndarray, w: np.ndarray, ok: np.ndarray,
                  blk: np.ndarray, n_p: int) -> np.ndarray:
        """Covariance of the shift parameters from the scores summed over BLOCK-second blocks.

        Neighbouring blocks count as correlated (Bartlett weight 1/2): pairs
        share samples, and tracker errors are slow.
        """
        B = self.n_blocks
        n_x = 3 * B
        H, _ = self._normal_equations(Jx, Jp, r, w, blk, n_p)
        H[n_x:, n_x:] += np.eye(n_p) * 1e-12
        score = np.zeros((len(r), n_x + n_p))
        gx = np.einsum("n,nik,ni->nk", w, Jx, r)
        for k in range(3):
            score[np.arange(len(r)), 3 * blk + k] = gx[:, k]
        score[:, n_x:] = np.einsum("n,nik,ni->nk", w, Jp, r)
        t = self.mid[ok]
        tb = np.floor((t - t.min()) / BLOCK).astype(int)
        G = np.zeros((tb.max() + 1, score.shape[1]))
        np.add.at(G, tb, score)
        M = G.T @ G + 0.5 * (G[:-1].T @ G[1:] + G[1:].T @ G[:-1])
        try:
            Hinv = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return np.full((n_p, n_p), np.inf)
        return (Hinv @ M @ Hinv)[n_x:, n_x:]


def _huber_weights(norm: np.ndarray, median: float) -> np.ndarray:
    """IRLS weights of a Huber loss with its threshold at 2.5 x the median residual."""
    c = max(2.5 * median, 1e-9)
    return np.where(norm <= c, 1.0, c / np.maximum(norm, 1e-15))


def _best_fit(problem: _Problem, fits: list[_Fit]) -> _Fit:
    """The fit that explains the device's motion best: a Huber cost over every device pair.

    Pairs the robot side does not answer at a fit's shift cost as much as a
    residual at the Huber threshold, so a shift by one period of a
    repetitive motion, which matches only part of the session, loses.
    """
    if len(fits) == 1:
        return fits[0]
    c = 2.5 * max(min(f.median for f in fits), 1e-9)
    costs = []
    for f in fits:
        _, valid = problem.chords(f.shifts)
        r = np.zeros(len(valid))
        if valid.any():
            r[valid] = np.linalg.norm(problem.residuals(f.shifts, f.R_X, valid), axis=1)
        huber = np.where(r <= c, 0.5 * r * r, c * r - 0.5 * c * c)
        costs.append((float(np.sum(huber[valid]) + c * c * np.sum(~valid)) / len(valid)))
    return fits[int(np.argmin(costs))]


def _search(device: RotationTrack, robot: RobotSide, time_cfg: TimeConfig, prior_shift: float,
            pairs: _Pairs | None = None) -> tuple[OffsetEstimate, _Fit | None, _Problem | None]:
    """Coarse candidates plus the prior, each refined with one common shift; the best one."""
    candidates = coarse_offsets(device, robot, time_cfg.max_offset)
    pairs = pairs if pairs is not None else _device_pairs(device)
    if len(pairs.a) < 20:
        return OffsetEstimate(time_cfg.offset, None, False, reason="too little rotation in the device motion"), None, None
    problem = _Problem(device, robot, pairs)
    best_corr = candidates[0][1] if candidates else float("nan")
    tried = [(s, c) for s, c in candidates if c >= time_cfg.min_correlation]
    starts = [s for s, _ in tried]
    if all(abs(s - prior_shift) > 0.05 for s in starts):
        starts.append(prior_shift)
    S = np.ones((len(robot.tracks), 1))
    fits = []
    for s in starts:
        fit = problem.fit(np.full(len(robot.tracks), s), S)
        if fit is not None:
            fits.append(fit)
    if not fits:
        return (OffsetEstimate(prior_shift, None, False, best_corr,
                               reason="the robot streams answer too few of the device's motions at any offset",
                               candidates=tuple(candidates)), None, problem)
    fit = _best_fit(problem, fits)
    shift = float(fit.shifts[0])
    std = float(math.sqrt(max(fit.cov[0, 0], 0.0))) if np.isfinite(fit.cov[0, 0]) else None
    reason = ""
    if not (candidates and best_corr >= time_cfg.min_correlation) and abs(shift - prior_shift) > 0.05:
        reason = f"rotation speeds do not correlate (best {best_corr:.2f} < {time_cfg.min_correlation})"
    elif std is None or std > time_cfg.max_std:
        reason = f"the motion does not fix the offset (std {std if std is not None else float('inf'):.3f} s > {time_cfg.max_std} s)"
    accepted = not reason
    est = OffsetEstimate(shift if accepted else prior_shift, std, accepted, best_corr, fit.median, reason,
                         tuple(candidates))
    return est, fit, problem


def estimate_time_offset(device_stamps: np.ndarray, device_quat_xyzw: np.ndarray, robot_stamps: np.ndarray,
                         robot_quat_xyzw: np.ndarray, time: TimeConfig | None = None,
                         max_gap: float = 0.5) -> OffsetEstimate:
    """The clock offset between two rigidly attached rotating bodies, without a guess.

    Args:
        device_stamps: (N,) device-clock stamps [s]; device_quat_xyzw: (N, 4) map_R_device.
        robot_stamps: (M,) robot-clock stamps [s]; robot_quat_xyzw: (M, 4) odom_R_mount.
        time: search range and acceptance thresholds (``TimeConfig`` defaults when None);
            its ``offset`` is kept when the motion cannot tell.
        max_gap: [s] no interpolation across a longer silence.

    Returns:
        The offset, device clock minus robot clock [s], with its std and evidence.
    """
    time = time or TimeConfig()
    device = track_from_quats(device_stamps, device_quat_xyzw, max_gap)
    robot = RobotSide([track_from_quats(robot_stamps, robot_quat_xyzw, max_gap)], ["robot"])
    est, _, _ = _search(device, robot, time, time.offset)
    return est


def refine_time_offset(device_stamps: np.ndarray, device_quat_xyzw: np.ndarray, robot_stamps: np.ndarray,
                       robot_quat_xyzw: np.ndarray, time_offset: float, max_gap: float = 0.5
                       ) -> tuple[float, float | None, float]:
    """A local refinement of a known offset (no coarse search): for a window of recent data.

    Returns:
        (time_offset [s], its std [s] or None, median rotation residual [rad]);
        the input offset and None when the window has too little rotation.
    """
    shifts, cov, median = refine_timing(device_stamps, device_quat_xyzw, [(robot_stamps, robot_quat_xyzw)],
                                        [time_offset], max_gap=max_gap)
    if cov is None:
        return time_offset, None, median
    return float(shifts[0]), float(math.sqrt(max(cov[0, 0], 0.0))), median


def refine_timing(device_stamps: np.ndarray, device_quat_xyzw: np.ndarray,
                  robot_tracks: list[tuple[np.ndarray, np.ndarray]], shifts: list[float] | np.ndarray,
                  separate: bool = False, max_gap: float = 0.5, iterations: int = 12
                  ) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Refine the shifts of robot rotation streams against the device, from a starting value.

    The mount orientation is the product of the robot tracks, left to right
    (for a robot: ``odom_R_footprint`` at the odometry stamps, then
    ``footprint_R_mount(q)`` at the joint stamps); track k's stamps plus
    ``shifts[k]`` are device time (odometry: ``time_offset``; joints:
    ``time_offset - joint_latency``).

    Args:
        device_stamps, device_quat_xyzw: (N,), (N, 4) map_R_device on the device clock.
        robot_tracks: [(stamps (M,), quat_xyzw (M, 4)), ...] on the robot clock.
        shifts: starting shifts [s], one per track.
        separate: refine each track's shift on its own (they must all turn); else one common shift.
        max_gap: [s] no interpolation across a longer silence.
        iterations: Gauss-Newton iterations at most (a start near the answer needs few).

    Returns:
        (shifts [s], their covariance [s^2] or None when the window cannot tell,
        median rotation residual [rad]).
    """
    shifts = np.asarray(shifts, dtype=float)
    device = track_from_quats(device_stamps, device_quat_xyzw, max_gap)
    robot = RobotSide([track_from_quats(st, q, max_gap) for st, q in robot_tracks],
                      [f"track{k}" for k in range(len(robot_tracks))])
    pairs = _device_pairs(device)
    if len(pairs.a) < 20:
        return shifts, None, float("nan")
    S = np.eye(len(shifts)) if separate else np.ones((len(shifts), 1))
    fit = _Problem(device, robot, pairs).fit(shifts, S, iterations=iterations)
    if fit is None:
        return shifts, None, float("nan")
    cov = S @ fit.cov @ S.T
    return fit.shifts, (cov if np.all(np.isfinite(cov)) else None), fit.median


# --------------------------------------------------------------------------- sessions


def _device_track(streams: SessionStreams, max_gap: float) -> RotationTrack:
    from estimator.io.session import jump_stretches

    dev = streams.device
    keep = np.ones(len(dev.stamps), dtype=bool)
    for start, end in jump_stretches(dev):
        keep[start:end] = False  # in a wrong map frame
    breaks = np.array([v != Event.OK for v in dev.verdicts], dtype=bool)
    # A dropped stretch (inside a jump) is a break for the sample after it.
    dropped_before = np.zeros(len(keep), dtype=bool)
    dropped_before[1:] = ~keep[:-1]
    breaks |= dropped_before
    idx = np.flatnonzero(keep)
    quat = np.array([dev.values[i].quat_xyzw for i in idx])
    return RotationTrack(dev.stamps[idx], quat, breaks[idx], max_gap)


def _pose_track(stream: Any, max_gap: float) -> RotationTrack:
    quat = np.array([v.quat_xyzw for v in stream.values])
    breaks = np.array([v == Event.GAP for v in stream.verdicts], dtype=bool)
    return RotationTrack(stream.stamps, quat, breaks, max_gap)


def _joint_track(stream: Any, robot: RobotModel, max_gap: float) -> RotationTrack:
    """footprint_R_mount(q) at the joint stamps (thinned to 5 ms)."""
    from estimator.io.session import interpolate_joints

    st = stream.stamps
    keep = np.ones(len(st), dtype=bool)
    if len(st) > 2:
        last = -np.inf
        for k, t in enumerate(st):
            if t - last >= 0.005:
                last = t
            else:
                keep[k] = False
    at = st[keep]
    names, q = interpolate_joints(stream, at)
    F = robot.footprint_T_mount_batch(names, q)
    breaks = np.array([v == Event.GAP for v in stream.verdicts], dtype=bool)[keep]
    return RotationTrack(at, Rotation.from_matrix(F[:, :3, :3]).as_quat(), breaks, max_gap)


def _moves(track: RotationTrack | None, min_rotation: float = 0.05) -> bool:
    """The track turns by at least ``min_rotation`` [rad] from its first orientation somewhere."""
    if track is None or len(track.stamps) < 2:
        return False
    return bool(np.max(qangle(qmul(qconj(track.quat_xyzw[:1]), track.quat_xyzw))) >= min_rotation)


def _log_hint(streams: SessionStreams, config: Config, robot_topic: str) -> float | None:
    """The time_offset [s] the bag's receive times suggest, or None."""
    lag = streams.log_minus_stamp
    dev_topic = config.topics.device_pose
    if dev_topic not in lag or robot_topic not in lag:
        return None
    # log - stamp = recorder - sender clock (+ transport): the difference is device - robot.
    return lag[robot_topic] - lag[dev_topic]


def estimate_timing(streams: SessionStreams, config: Config) -> Timing:
    """Clock offset and joint latency of a session's streams (``estimator.io.session.SessionStreams``).

    See the module docstring for the method and the rules for weak evidence.
    """
    tcfg = config.time
    has_joints = streams.robot is not None and streams.joints is not None
    no_latency = "config" if has_joints else "none"
    latency0 = tcfg.joint_latency if has_joints else 0.0

    def kept(details: dict[str, Any]) -> Timing:
        return Timing(tcfg.offset, None, latency0, None, "config", no_latency, details)

    if not tcfg.estimate:
        return kept({"estimated": False})
    max_gap = config.validation.max_gap
    device = _device_track(streams, max_gap)
    tracks: list[RotationTrack] = []
    names: list[str] = []
    if streams.robot is None:
        tracks.append(_pose_track(streams.mount, max_gap))
        names.append("mount")
    else:
        if streams.odom is not None:
            tracks.append(_pose_track(streams.odom, max_gap))
            names.append("odom")
        if streams.joints is not None:
            tracks.append(_joint_track(streams.joints, streams.robot, max_gap))
            names.append("joints")
    if not tracks:
        return kept({"reason": "no robot stream"})
    moving = dict(zip(names, (_moves(tr) for tr in tracks)))
    if not any(moving.values()):
        return kept({"reason": "the robot side never turns"})
    robot = RobotSide(tracks, names)
    # Prior shifts (stamp -> device time) of each stream: the configured timing.
    prior = {"mount": tcfg.offset, "odom": tcfg.offset, "joints": tcfg.offset - tcfg.joint_latency}
    first_moving = next(n for n in names if moving[n])
    # One common shift first: coarse search, candidates, the best refined.
    est, fit, problem = _search(device, robot, tcfg, prior[first_moving])
    details: dict[str, Any] = {
        "correlation": None if not math.isfinite(est.correlation) else round(float(est.correlation), 4),
        "candidates": [[round(o, 4), round(c, 4)] for o, c in est.candidates],
        "streams": names,
    }
    if fit is None or not est.accepted:
        details["reason"] = est.reason
        log.info("time offset not estimated: %s; keeping %.4f s", est.reason, tcfg.offset)
        return kept(details)
    details["rotation_residual_median"] = round(fit.median, 6)
    details["pairs"] = fit.valid_pairs
    details["short_pair_rotation_xyzw"] = [round(float(v), 6) for v in fit.mean_R_X]
    shift = float(fit.shifts[0])
    std = est.std
    if names == ["mount"]:
        return Timing(shift, std, 0.0, None, "motion", "none", details)
    if moving.get("odom") and moving.get("joints"):
        # Odometry and joints both turn the mount: their shifts apart (offset and latency both seen).
        fit2 = problem.fit(fit.shifts.copy(), np.eye(2), R_X0=fit.R_X)
        if fit2 is not None:
            C = fit2.cov
            sd = np.sqrt(np.maximum(np.diag(C), 0.0))
            lat_sd = math.sqrt(max(C[0, 0] + C[1, 1] - 2 * C[0, 1], 0.0))
            if sd[0] <= tcfg.max_std and lat_sd <= tcfg.max_std:
                details["rotation_residual_median"] = round(fit2.median, 6)
                details["separate_shifts"] = True
                s_odom, s_joint = float(fit2.shifts[0]), float(fit2.shifts[1])
                return Timing(s_odom, float(sd[0]), s_odom - s_joint, lat_sd, "motion", "motion", details)
            details["separate_shifts"] = False
            details["separate_std"] = [round(float(sd[0]), 6), round(lat_sd, 6)]
        details["latency_note"] = "odometry and joints could not be told apart: one common shift, the latency kept"
        return Timing(shift, std, latency0, None, "motion", "config", details)
    if moving.get("odom"):
        # Only the base turns: the offset is seen, the latency is not.
        return Timing(shift, std, latency0, None, "motion", no_latency, details)
    # Only the joints turn the mount: one shift, offset - latency; split by the bag's receive times.
    hint = _log_hint(streams, config, config.topics.joint_states)
    offset = hint if hint is not None else tcfg.offset
    source = "log_times" if hint is not None else "config"
    latency = offset - shift
    if abs(latency) > tcfg.max_joint_latency:
        details["latency_note"] = (f"joint shift {shift:+.4f} s is {latency:+.4f} s from the {source} offset, "
                                   f"beyond max_joint_latency: taken as a clock offset")
        return Timing(shift, std, latency0, None, "motion", "config", details)
    details["latency_note"] = ("no base rotation: only offset - latency is seen; the offset is "
                               + ("the bag's receive-time hint" if hint is not None else "the configured one"))
    return Timing(offset, None, latency, std, source, "motion", details)
