"""Data-driven linear prediction of the pseudo-open-loop (POL) modes, d frames ahead (pure numpy).

In the controlled KL modes the measurement is o_t ~ w_t + v_(t-d): the turbulence plus the command
the DM took d frames earlier. Removing that command gives the pseudo-open-loop modes

    y_t = c_t - u_(t-d),   c_t = M^+ o_t,   u_t = M^+ v_t           [nm]

which do not depend on the controller, so a predictor of y fitted on telemetry of one controller
holds for another. The predictor is linear in the last n frames (the empirical orthogonal function,
EOF, filter of Guyon & Males 2017, arXiv:1707.00570; van Kooten et al. 2021, JATIS 7, 019001):

    y_hat_(t+d) = sum_(k<n) F_k y_(t-k),

fitted by Tikhonov-regularised least squares, either on all modes at once ('eof': each F_k a full
m x m matrix, so a frozen-flow translation that moves energy between modes is predicted) or per
mode ('modal': each F_k diagonal). Every mode is scaled to unit rms for the fit, so one relative
lambda suits modes whose variances span decades; lambda is chosen per predicted mode on a held-out
split (the newest fraction of the samples), then the filter is refitted on all of them.

- `PseudoOpenLoop`: y_t by frame in a ring, with the commands as the DM took them, and whether
  every input was clean (answered as sent);
- `LagVector`: the last n POL frames, newest first, as the predictor reads them;
- `fit_predictor`: the least-squares fit -> `LinearPredictor`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NONE = -(1 << 62)
"""Frame number of an empty slot."""

REGRESSORS = ("eof", "modal")
"""'eof': full spatio-temporal filter (all modes, n frames); 'modal': one n-tap filter per mode."""


class PseudoOpenLoop:
    """The POL ring: y_t = c_t - u_(t-d) for the last `capacity` frames, keyed by frame number.

    `command(frame, u, clean)` stores the modal command the DM took for a frame (clean: it took the
    controller's answer as sent); `residual(frame, c)` then forms y_frame from u_(frame-d). A frame
    whose command is unknown (a gap, a new plant session) has no y."""

    def __init__(self, n_modes: int, delay: int, capacity: int):
        self.m, self.d, self.capacity = int(n_modes), int(delay), int(capacity)
        self.y = np.zeros((self.capacity, self.m))
        """POL modes by slot frame % capacity [nm]."""
        self.frames = np.full(self.capacity, NONE, np.int64)
        """The frame each slot holds (NONE: none) [frames]."""
        self.clean = np.zeros(self.capacity, bool)
        """The slot's y came from a command the DM took as answered."""
        self._u = np.zeros((self.d + 1, self.m))
        self._u_frame = np.full(self.d + 1, NONE, np.int64)
        self._u_clean = np.zeros(self.d + 1, bool)
        self.newest = -1
        """The newest frame with a y (-1: none) [frames]."""

    def reset(self) -> None:
        """Forget everything (a new plant session: frame numbers restart)."""
        self.frames.fill(NONE)
        self._u_frame.fill(NONE)
        self.newest = -1

    def command(self, frame: int, u: np.ndarray, clean: bool) -> None:
        """u_frame: the modal command the DM took after frame `frame` [nm]."""
        i = frame % (self.d + 1)
        self._u[i] = u
        self._u_frame[i], self._u_clean[i] = frame, clean

    def residual(self, frame: int, c: np.ndarray) -> np.ndarray | None:
        """y_frame = c - u_(frame-d) (a view into the ring), or None when u_(frame-d) is unknown."""
        j = (frame - self.d) % (self.d + 1)
        i = frame % self.capacity
        if self._u_frame[j] != frame - self.d:
            self.frames[i] = NONE
            return None
        np.subtract(c, self._u[j], out=self.y[i])
        self.frames[i], self.clean[i] = frame, self._u_clean[j]
        self.newest = frame
        return self.y[i]

    def segments(self, newest: int, window: int, min_length: int) -> list[np.ndarray]:
        """Copies of the runs of consecutive clean frames among the `window` frames up to `newest`,
        oldest first, each (T >= min_length, m) [nm]."""
        first = max(newest - min(window, self.capacity) + 1, 0)
        wanted = np.arange(first, newest + 1)
        slots = wanted % self.capacity
        ok = (self.frames[slots] == wanted) & self.clean[slots]
        edges = np.flatnonzero(np.diff(np.concatenate(([0], ok.view(np.int8), [0]))))
        return [self.y[slots[a:b]] for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_length]


class LagVector:
    """The last n POL frames, newest first: h = [y_t, y_(t-1), ..., y_(t-n+1)] (n m,) [nm]."""

    def __init__(self, n_modes: int, history: int):
        self.m, self.n = int(n_modes), int(history)
        self.h = np.zeros(self.n * self.m)
        self.frame = -1
        """Frame of the newest entry [frames]."""
        self.run = 0
        """Consecutive frames in h, up to n (the prediction needs n) [frames]."""

    def push(self, frame: int, y: np.ndarray | None) -> None:
        """y_frame (None: unknown, the history restarts)."""
        if y is None:
            self.run = 0
            return
        self.run = min(self.run + 1, self.n) if frame == self.frame + 1 else 1
        self.h[self.m:] = self.h[: -self.m]  # numpy buffers overlapping copies
        self.h[: self.m] = y
        self.frame = frame

    @property
    def full(self) -> bool:
        return self.run >= self.n


MAX_RAISES = 4
"""Times a fit raises a lambda 10x at most for the loop to be stable down to the minimum sensor response [-]."""

@dataclass
class LinearPredictor:
    """y_hat_(t+d) = F h_t, h_t the `LagVector` [nm]; F0 acts on y_t, Frest on the older frames, so
    that Frest h can be computed between frames (`partial`) and only F0 y_t on the critical path."""

    F: np.ndarray
    """The filter (m, n m) [-]."""
    history: int
    """n [frames]."""
    delay: int
    """d [frames]."""
    regressor: str
    """'eof' or 'modal'."""
    lambdas: np.ndarray
    """Relative Tikhonov weight chosen for each predicted mode (m,) [-]."""
    samples: int
    """Training samples of the final fit [frames]."""
    holdout_error: float
    """Held-out prediction error / held-out POL power, all modes scaled to unit rms (NaN: no split) [-]."""
    raised: int = 0
    """Times a lambda was raised 10x for the loop to be stable down to the minimum sensor response, at
    most over the modes ('modal': each mode's own, only where its loop needed it; 'eof': every
    lambda together) [-]."""
    raised_modes: int = 0
    """Predicted modes whose lambda was raised [-]."""
    stable: bool = True
    """The loop with this predictor is stable down to the minimum sensor response (False: it was not,
    even with the lambdas raised MAX_RAISES times; the controller then does not use it)."""

    def __post_init__(self) -> None:
        m = self.F.shape[0]
        self.F0 = np.ascontiguousarray(self.F[:, :m])
        self.Frest = np.ascontiguousarray(self.F[:, m:])

    def partial(self, older: np.ndarray) -> np.ndarray:
        """Frest [y_(t-1), ..., y_(t-n+1)]: the part of frame t's prediction known before o_t [nm]."""
        return self.Frest @ older

    def predict(self, h: np.ndarray, partial: np.ndarray | None = None) -> np.ndarray:
        """y_hat_(t+d) from the lag vector h (n m,), or from y_t = h[:m] and a `partial` [nm]."""
        m = self.F0.shape[0]
        if partial is None:
            return self.F @ h
        return self.F0 @ h[:m] + partial


def _scaled_segments(segments: list[np.ndarray], scale: np.ndarray) -> list[np.ndarray]:
    return [np.ascontiguousarray(s / scale) for s in segments]


def _samples(T: int, n: int, d: int) -> int:
    return max(T - n - d + 1, 0)


def _grams(segs: list[np.ndarray], n: int, d: int, full: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Normal equations of the lagged regression over the segments: G = X^T X, B = X^T Z and the
    target power Z^T Z per mode, X's rows h_t (lag-major), Z's rows y_(t+d). full: G (n m, n m) and
    B (n m, m); else per mode only: G (m, n, n) and B (m, n). Returns (G, B, zz (m,), samples)."""
    m = segs[0].shape[1] if segs else 0
    G = np.zeros((n * m, n * m)) if full else np.zeros((m, n, n))
    B = np.zeros((n * m, m)) if full else np.zeros((m, n))
    zz, count = np.zeros(m), 0
    for Y in segs:
        N = _samples(len(Y), n, d)
        if N == 0:
            continue
        lags = [Y[n - 1 - k: n - 1 - k + N] for k in range(n)]  # row slices: contiguous, BLAS-ready
        Z = Y[n - 1 + d: n - 1 + d + N]
        for k in range(n):
            if full:
                B[k * m:(k + 1) * m] += lags[k].T @ Z
                for j in range(k, n):
                    g = lags[k].T @ lags[j]
                    G[k * m:(k + 1) * m, j * m:(j + 1) * m] += g
                    if j != k:
                        G[j * m:(j + 1) * m, k * m:(k + 1) * m] += g.T
            else:
                B[:, k] += np.einsum("ti,ti->i", lags[k], Z)
                for j in range(k, n):
                    g = np.einsum("ti,ti->i", lags[k], lags[j])
                    G[:, k, j] += g
                    G[:, j, k] = G[:, k, j]
        zz += np.einsum("ti,ti->i", Z, Z)
        count += N
    return G, B, zz, count


def _split(segments: list[np.ndarray], n: int, d: int, fraction: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Samples in time order: the newest `fraction` of them held out (a segment cut between its
    samples keeps the rows each side needs)."""
    counts = [_samples(len(s), n, d) for s in segments]
    held = int(round(fraction * sum(counts)))
    train, val, left = [], [], sum(counts) - held  # training samples still to take
    for s, c in zip(segments, counts):
        if left >= c:
            train.append(s)
        elif left <= 0:
            val.append(s)
        else:
            train.append(s[: left + n + d - 1])
            val.append(s[left:])
        left -= c
    return train, val


def _solve_modal(G: np.ndarray, B: np.ndarray, rel_per_mode: np.ndarray) -> np.ndarray:
    """w (m, n): per mode (G_j + lam_j I)^-1 B_j."""
    n = G.shape[1]
    return np.linalg.solve(G + rel_per_mode[:, None, None] * np.eye(n), B[:, :, None])[:, :, 0]


def pol_loop_radius(F: np.ndarray, history: int, delay: int, response: float, gain: float, leak: float,
                    steps: int = 1500, seed: int = 0) -> float:
    """Spectral radius of the loop the POL closes when the sensor's response is `response` < 1.

    With o_t = gamma (w_t + u_(t-d)) the POL is y_t = gamma w_t - (1 - gamma) u_(t-d): the command
    leaks back into its own regressor. With the law u_t = (leak - g) u_(t-1) - g F h_t this is the
    autonomous recursion iterated here from a random state (renormalised; the growth per step over
    the second half is the radius) [-]; < 1: the loop is stable at that response."""
    m, n, d = F.shape[0], int(history), int(delay)
    rng = np.random.default_rng(seed)
    Y, U = rng.standard_normal((n, m)), rng.standard_normal((d, m))
    a, leakback = leak - gain, 1.0 - response
    logs, counted = 0.0, 0
    for t in range(steps):
        y = -leakback * U[d - 1]
        Y[1:] = Y[:-1]
        Y[0] = y
        u = a * U[0] - gain * (F @ Y.ravel())
        U[1:] = U[:-1]
        U[0] = u
        if t % 25 == 24:
            norm = np.sqrt(np.sum(Y * Y) + np.sum(U * U))
            if not np.isfinite(norm) or norm == 0.0:
                return float("inf") if not np.isfinite(norm) else 0.0
            Y /= norm
            U /= norm
            if t >= steps // 2:
                logs, counted = logs + np.log(norm), counted + 25
    return float(np.exp(logs / max(counted, 1)))


def modal_loop_radius(w: np.ndarray, delay: int, response: float, gain: float, leak: float) -> np.ndarray:
    """Per mode, the spectral radius of the loop that `pol_loop_radius` iterates, for a 'modal'
    predictor: mode j's own n-tap filter w[j] (m, n), newest tap first [-]. The modes' loops do not
    couple, so each is exact from the eigenvalues of its (n + d) x (n + d) state matrix, the state
    (y_t .. y_(t-n+1), u_(t-1) .. u_(t-d)); the largest is `pol_loop_radius` of the diagonal filter."""
    w = np.atleast_2d(np.asarray(w, float))
    m, n = w.shape
    d = int(delay)
    a, leakback = leak - gain, 1.0 - response
    A = np.zeros((m, n + d, n + d))
    A[:, 0, n + d - 1] = -leakback                       # y_t = -(1 - gamma) u_(t-d)
    for k in range(1, n):
        A[:, k, k - 1] = 1.0                             # the older y's shift
    A[:, n, n] += a                                      # u_t = (leak - g) u_(t-1) - g sum_k w_k y_(t-k)
    A[:, n, n + d - 1] += gain * w[:, 0] * leakback      #   (its y_t term through y_t's own row)
    A[:, n, :n - 1] -= gain * w[:, 1:]
    for i in range(1, d):
        A[:, n + i, n + i - 1] = 1.0                     # the older u's shift
    return np.max(np.abs(np.linalg.eigvals(A)), axis=1)


def fit_predictor(segments: list[np.ndarray], history: int, delay: int, regressor: str = "eof",
                  regularisation: tuple[float, ...] | list[float] = (1e-4, 1e-3, 1e-2, 1e-1, 1.0),
                  holdout_fraction: float = 0.25, min_response: float = 0.0, gain: float = 1.0,
                  leak: float = 1.0) -> LinearPredictor | None:
    """The least-squares d-step predictor from n frames of POL telemetry.

    segments: runs of consecutive clean POL frames, each (T, m) [nm]; regularisation: candidate
    Tikhonov weights lambda relative to the (unit) mean feature power, one is fixed, several are
    chosen per predicted mode on the held-out split; min_response > 0: lambda is raised 10x at a
    time (up to MAX_RAISES times) until the loop the command law (gain, leak) closes through the POL
    is stable for sensor responses down to it: per mode, only where that mode's own loop needs it
    ('modal', `modal_loop_radius`), or every lambda together ('eof', `pol_loop_radius`); None when
    there are too few samples."""
    n, d = int(history), int(delay)
    if regressor not in REGRESSORS:
        raise ValueError(f"regressor must be one of {REGRESSORS}, not {regressor!r}")
    segments = [s for s in segments if _samples(len(s), n, d) > 0]
    total = sum(_samples(len(s), n, d) for s in segments)
    if total < 2 * n + 1:
        return None
    m = segments[0].shape[1]
    rows = np.concatenate(segments)
    scale = np.sqrt(np.mean(rows * rows, axis=0))
    scale = np.where(scale > 1e-12 * max(scale.max(), 1e-300), scale, 1.0)  # modes with no signal: as they are
    segs = _scaled_segments(segments, scale)
    full = regressor == "eof"
    rel = np.asarray(sorted(regularisation), float)
    choice = np.zeros(m, np.int64)
    holdout = float("nan")
    if len(rel) > 1 and holdout_fraction > 0:
        train, val = _split(segs, n, d, holdout_fraction)
        Gt, Bt, _, Nt = _grams(train, n, d, full)
        Gv, Bv, zzv, Nv = _grams(val, n, d, full)
        if Nt > n and Nv > 0:
            errors = np.empty((len(rel), m))
            if full:
                e, V = np.linalg.eigh(Gt)
                Btr, Bvr, Gvr = V.T @ Bt, V.T @ Bv, V.T @ Gv @ V
                for i, r in enumerate(rel):
                    Q = Btr / (e + r * Nt)[:, None]
                    errors[i] = zzv - 2 * np.einsum("ij,ij->j", Q, Bvr) + np.einsum("ij,ij->j", Q, Gvr @ Q)
            else:
                for i, r in enumerate(rel):
                    w = _solve_modal(Gt, Bt, np.full(m, r * Nt))
                    errors[i] = zzv - 2 * np.einsum("jk,jk->j", w, Bv) + np.einsum("jk,jkl,jl->j", w, Gv, w)
            choice = np.argmin(errors, axis=0)
            holdout = float(errors[choice, np.arange(m)].sum() / max(zzv.sum(), 1e-300))
    G, B, _, N = _grams(segs, n, d, full)
    scaled = np.tile(scale, n)
    responses = (min_response, 0.5 * (1.0 + min_response))
    if full:
        e, V = np.linalg.eigh(G)
        raised = 0
        while True:  # the modes' loops couple through F: every lambda together
            lam = rel[choice] * N * 10.0**raised
            W = V @ ((V.T @ B) / (e[:, None] + lam[None, :]))  # column j: (G + lam_j I)^-1 B_j
            F = W.T * scale[:, None] / scaled[None, :]  # back to nm: y_hat_j = s_j sum W (y / s)
            stable = min_response <= 0.0 or all(pol_loop_radius(F, n, d, r, gain, leak) < 1.0 for r in responses)
            if stable or raised == MAX_RAISES:
                break
            raised += 1
        raises = np.full(m, raised)
    else:
        # each mode's loop on its own (exact, `modal_loop_radius`): lambda is raised only where that
        # mode's loop needs it, so a slow, well predicted mode (tip/tilt) keeps its sharp filter
        raises = np.zeros(m, np.int64)
        while True:
            w = _solve_modal(G, B, rel[choice] * N * 10.0**raises)  # (m, n); scaling cancels per mode
            if min_response <= 0.0:
                stable = True
                break
            radius = np.max([modal_loop_radius(w, d, r, gain, leak) for r in responses], axis=0)
            grow = (radius >= 1.0) & (raises < MAX_RAISES)
            stable = bool(np.all(radius < 1.0))
            if not grow.any():
                break
            raises[grow] += 1
        W = np.zeros((n * m, m))
        for k in range(n):
            W[k * m + np.arange(m), np.arange(m)] = w[:, k]
        F = W.T * scale[:, None] / scaled[None, :]
    return LinearPredictor(F=F, history=n, delay=d, regressor=regressor, lambdas=rel[choice] * 10.0**raises,
                           samples=int(N), holdout_error=holdout, raised=int(raises.max(initial=0)),
                           raised_modes=int(np.count_nonzero(raises)), stable=stable)


__all__ = ["REGRESSORS", "LagVector", "LinearPredictor", "PseudoOpenLoop", "fit_predictor", "modal_loop_radius",
           "pol_loop_radius"]
