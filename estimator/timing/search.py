"""The clock-offset search on arrays: rotation-speed correlation, then a refinement on motion pairs.

Everything here takes stamps and quaternions (or ``timing.tracks``), no
files or sessions: ``estimate_time_offset`` (a coarse search without a
guess, then the refinement), ``refine_time_offset`` and ``refine_timing``
(the refinement alone, from a starting value: what the daemon runs on its
buffers, ``timing.online``), and ``search_offset`` on tracks, from which
``timing.offline`` builds a session's timing.

A robot stream's *shift* [s] is what is added to its stamps to put them on
the device clock: ``time_offset`` (device clock minus robot clock) for
odometry and /mount/pose, ``time_offset - joint_latency`` for joint states
(the signs are ``timing.offline``'s).

Method:

1. Coarse, no guess: the angular speed |omega(t)| [rad/s] of the device and
   of the mount is the same whatever X is (frame-invariant). Both are
   sampled on uniform grids of their own clocks (``COARSE_STEP``) and
   cross-correlated by FFT, normalised over each lag's overlap (masked),
   over +-``time.max_offset``. Peaks are ranked by that correlation weighted
   by how much of both signals the overlap holds (a repetitive motion
   matches itself one period off over part of the session only); the best
   few, refined by a parabola, are candidates, with the configured offset
   itself.
2. Fine: for short motion pairs (device samples ``PAIR_SPANS`` apart) the
   rotation part of the hand-eye residual, ``Log(dR_dev^-1 R_X^-1 dR_mount
   R_X)`` [rad], is minimised over R_X = mount_R_device (one per
   ``ROTATION_BLOCK`` seconds: a tracker's orientation wanders slowly, a
   strap slips) and the shift(s) by robust (Huber) Gauss-Newton, the robot
   side interpolated at the shifted stamps. Short pairs keep tracker drift
   out. Of the candidates, the one with the lowest Huber cost over all
   device pairs (pairs the robot cannot answer cost the threshold) wins. Its
   std is a sandwich over ``BLOCK``-second blocks of residuals (pairs that
   share samples, slow tracker errors).
3. Weak evidence: a correlation below ``time.min_correlation``, too little
   rotation, or a refined std above ``time.max_std`` keeps the configured
   offset and says why (``OffsetEstimate.reason``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from estimator.config import TimeConfig
from estimator.core.poses import quat_angle, quat_conj, quat_exp, quat_log, quat_mul
from estimator.timing.tracks import RobotSide, RotationTrack, track_from_quats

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
SCREEN_ITERATIONS = 3  # Gauss-Newton iterations that rank the coarse candidates; the best one goes on to the end
SHIFT_TOLERANCE = 1e-6  # s: a fit whose shifts moved less than this on two iterations in a row has converged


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
    speed = quat_angle(quat_mul(quat_conj(Ra), Rb)) / (2.0 * half)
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
    dB = quat_mul(quat_conj(device.quat_xyzw[a]), device.quat_xyzw[b])
    turning = quat_angle(dB) >= MIN_PAIR_ROTATION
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
class PairFit:
    """One refinement's answer (``PairProblem.fit``).

    Attributes:
        shifts: (K,) the robot tracks' shifts [s] (stamp + shift = device time).
        R_X: (B, 4) mount_R_device per rotation block, quaternions xyzw.
        cov: covariance [s^2] of the free shift parameters (``p`` of ``PairProblem.fit``).
        median: median rotation residual of the pairs [rad].
        valid_pairs: how many device pairs the robot side answered.
        converged: the Gauss-Newton steps became negligible within the iterations.
        resume: where the Gauss-Newton stood (start shifts, p, iterations done, restarts left,
            shifts settled): ``PairProblem.fit(..., resume=)`` goes on from there exactly.
    """

    shifts: np.ndarray
    R_X: np.ndarray
    cov: np.ndarray
    median: float
    valid_pairs: int
    converged: bool
    resume: tuple | None = None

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


class PairProblem:
    """Rotation hand-eye residuals of short device pairs against the robot side at shifted stamps.

    R_X has one value per ROTATION_BLOCK seconds: a tracker's orientation
    wanders slowly over minutes (VIO), a strap slips, and one R_X for all
    would leave residuals that a wrong shift can match as well.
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
        return quat_mul(quat_conj(Ra), Rb), va & vb

    @staticmethod
    def _residual(dA: np.ndarray, dB: np.ndarray, R_X: np.ndarray) -> np.ndarray:
        """Log(dB^-1 R_X^-1 dA R_X), (P, 3) [rad]: zero when A X = X B holds for the rotations."""
        return quat_log(quat_mul(quat_conj(dB), quat_mul(quat_conj(R_X), quat_mul(dA, R_X))))

    def residuals(self, shifts: np.ndarray, R_X: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Residuals (P', 3) of the pairs in ``mask``; R_X (B, 4) per block."""
        dA, _ = self.chords(shifts, mask)
        return self._residual(dA, self.pairs.dB[mask], R_X[self.block[mask]])

    def initial_R_X(self, shifts: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
        """A starting R_X (B, 4) xyzw, the same for every block: the rotation axes aligned (None without rotation)."""
        dA, _ = self.chords(shifts, mask)
        q = _kabsch(quat_log(dA), quat_log(self.pairs.dB[mask]))
        return None if q is None else np.tile(q, (self.n_blocks, 1))

    def fit(self, shifts0: np.ndarray, S: np.ndarray, iterations: int = 12, R_X0: np.ndarray | None = None,
            restarts: int = 4, resume: PairFit | None = None) -> PairFit | None:
        """Robust Gauss-Newton over R_X (3 per block) and p (shifts = shifts0 + S p).

        It stops once the shifts moved less than ``SHIFT_TOLERANCE`` on two
        iterations in a row (or everything stands still), else after ``iterations``.
        ``resume``: an earlier fit of this problem stopped short (fewer
        iterations): go on from where it stood, to the same answer as one
        uninterrupted fit of ``iterations`` in all (``shifts0``, ``R_X0``,
        ``restarts`` are its).

        Returns None when too few pairs lie inside the robot streams or the
        device does not turn.
        """
        n_p = S.shape[1]
        B = self.n_blocks
        n_x = 3 * B
        done = 0
        settled = False
        p = np.zeros(n_p)
        if resume is not None and resume.resume is not None:
            shifts0, p0, done, restarts, settled = resume.resume
            p = p0.copy()
            R_X0 = resume.R_X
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
        converged = False
        for _ in range(max(0, iterations - done)):
            done += 1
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
                Jx[:, :, k] = (self._residual(dA, dB, quat_mul(Rk, quat_exp(e)))
                               - self._residual(dA, dB, quat_mul(Rk, quat_exp(-e)))) / (2 * h)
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
            R_X = quat_mul(R_X, quat_exp(step[:n_x].reshape(B, 3)))
            p = p + dp_step
            still = np.max(np.abs(dp_step), initial=0.0) < SHIFT_TOLERANCE
            if still and (np.max(np.abs(step[:n_x])) < 1e-9 or settled):
                # The shifts are what is estimated: once they stand still, the R_X of blocks the
                # motion hardly constrains may go on wandering without moving them.
                converged = True
                break
            settled = still
            if np.max(np.abs(p), initial=0.0) > margin and restarts > 0:
                # The answer left the pairs chosen for it: start again from there.
                return self.fit(shifts0 + S @ p, S, iterations, R_X, restarts - 1)
        if done == 0:  # resumed after the last iteration: nothing moved
            return resume
        shifts = shifts0 + S @ p
        r = self.residuals(shifts, R_X, ok)
        norm = np.linalg.norm(r, axis=1)
        med = float(np.median(norm))
        w = _huber_weights(norm, med)
        cov = self._sandwich(Jx, Jp, r, w, ok, blk, n_p)
        return PairFit(shifts, R_X, cov, med, int(ok.sum()), converged,
                       None if converged else (shifts0, p.copy(), done, restarts, settled))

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


def _best_fit(problem: PairProblem, fits: list[PairFit]) -> PairFit:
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
        costs.append(float(np.sum(huber[valid]) + c * c * np.sum(~valid)) / len(valid))
    return fits[int(np.argmin(costs))]


def search_offset(device: RotationTrack, robot: RobotSide, time_cfg: TimeConfig, prior_shift: float
                  ) -> tuple[OffsetEstimate, PairFit | None, PairProblem | None]:
    """Coarse candidates plus the prior, each refined with one common shift of all robot tracks; the best one.

    Args:
        device: map_R_device on the device clock.
        robot: the robot side (its tracks on the robot clock).
        time_cfg: search range and acceptance thresholds; its ``offset`` is
            kept when the device has too little rotation.
        prior_shift: the configured shift [s], tried as a candidate and kept when the motion cannot tell.

    Returns:
        The estimate (the common shift as ``time_offset`` [s]); the winning fit
        (None when nothing could be fitted); the problem, for further fits from
        that answer (None when the device has too little rotation).
    """
    candidates = coarse_offsets(device, robot, time_cfg.max_offset)
    pairs = _device_pairs(device)
    if len(pairs.a) < 20:
        too_little = OffsetEstimate(time_cfg.offset, None, False, reason="too little rotation in the device motion")
        return too_little, None, None
    problem = PairProblem(device, robot, pairs)
    best_corr = candidates[0][1] if candidates else float("nan")
    tried = [(s, c) for s, c in candidates if c >= time_cfg.min_correlation]
    starts = [s for s, _ in tried]
    if all(abs(s - prior_shift) > 0.05 for s in starts):
        starts.append(prior_shift)
    S = np.ones((len(robot.tracks), 1))
    fits = []
    for s in starts:
        # Every candidate a few iterations only: enough to rank them (a wrong peak stays far worse).
        fit = problem.fit(np.full(len(robot.tracks), s), S, iterations=SCREEN_ITERATIONS if len(starts) > 1 else 12)
        if fit is not None:
            fits.append(fit)
    if fits and len(starts) > 1:
        best = _best_fit(problem, fits)
        if best.resume is not None:  # the winner alone refined to the end, as if never stopped
            fits = [problem.fit(best.shifts, S, iterations=12, resume=best) or best]
        else:
            fits = [best]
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
        std_shown = std if std is not None else float("inf")
        reason = f"the motion does not fix the offset (std {std_shown:.3f} s > {time_cfg.max_std} s)"
    accepted = not reason
    est = OffsetEstimate(shift if accepted else prior_shift, std, accepted, best_corr, fit.median, reason,
                         tuple(candidates))
    return est, fit, problem


def estimate_time_offset(device_stamps: np.ndarray, device_quat_xyzw: np.ndarray, robot_stamps: np.ndarray,
                         robot_quat_xyzw: np.ndarray, time: TimeConfig | None = None,
                         max_gap: float = 0.5) -> OffsetEstimate:
    """The clock offset between two rigidly attached rotating bodies, without a guess.

    Args:
        device_stamps: (N,) device-clock stamps [s].
        device_quat_xyzw: (N, 4) map_R_device at ``device_stamps``.
        robot_stamps: (M,) robot-clock stamps [s].
        robot_quat_xyzw: (M, 4) odom_R_mount at ``robot_stamps``.
        time: search range and acceptance thresholds (``TimeConfig`` defaults when None);
            its ``offset`` is kept when the motion cannot tell.
        max_gap: [s] no interpolation across a longer silence.

    Returns:
        The offset, device clock minus robot clock [s], with its std and evidence.
    """
    time = time or TimeConfig()
    device = track_from_quats(device_stamps, device_quat_xyzw, max_gap)
    robot = RobotSide([track_from_quats(robot_stamps, robot_quat_xyzw, max_gap)], ["robot"])
    est, _, _ = search_offset(device, robot, time, time.offset)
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
        device_stamps: (N,) device-clock stamps [s].
        device_quat_xyzw: (N, 4) map_R_device at ``device_stamps``.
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
    fit = PairProblem(device, robot, pairs).fit(shifts, S, iterations=iterations)
    if fit is None:
        return shifts, None, float("nan")
    cov = S @ fit.cov @ S.T
    return fit.shifts, (cov if np.all(np.isfinite(cov)) else None), fit.median


__all__ = [
    "OffsetEstimate", "PairFit", "PairProblem", "coarse_offsets", "correlate_speeds", "estimate_time_offset",
    "refine_time_offset", "refine_timing", "rotation_speed", "search_offset",
]
