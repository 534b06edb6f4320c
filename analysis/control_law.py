"""Linear analysis of a controller's behaviour (paper section 5): the control-law estimate C^ = H^s H^+.

Any controller that adds an increment to its leaky previous command, v_t = alpha v_(t-1) + a_t, is
approximated by the linear law

    a_t = v_t - alpha v_(t-1) = C^ [o_t; o_(t-1); ...; o_(t-L+1)]

with v the DM command (telemetry `plant/command`, the command computed from frame t), o the
reconstructed residual (telemetry `plant/obs`, in DM command units), alpha the leak
(`control.leak` of the run's config) and L the number of lags (L = 2: the paper's [o_t; o_(t-1)]).
Stacking l timesteps as rows, X = H^T (l x L n) and Y = (H^s)^T (l x n), C^ = (X^+ Y)^T: column
block k of C^ (columns k n .. (k+1) n - 1) weighs the measurements of lag k, and within a block
actuator j, in the order of the actuator vectors. Row i of C^ is the command of actuator i.

Actuators. The fit is restricted to the *fully illuminated* actuators, as in the paper: by
definition here an actuator whose 8 neighbours on the DM grid (`calibration/mask`, n x n, valid
cells in row-major order = the order of the actuator vectors) are all valid actuators
(`interior_depth` = 1; depth d: every cell within d grid steps, in the Chebyshev sense, is valid).
On PAPYRUS (17 x 17 grid, 241 actuators) depth 1 keeps 177 actuators and depth 2 keeps 121, the
nearer to the paper's 124 (the paper's own selection is from the pupil illumination and is not
given). The measurements live in the controlled-mode subspace (209 of 241 modes on PAPYRUS), so on
all actuators H is rank deficient; on the interior actuators it is (nearly) full rank.

Samples. Rows are timesteps t of the evaluation window (t >= stats_from + max(L - 1, 1)) whose
window t - max(L - 1, 1) .. t holds consecutive frame numbers (no missing frame), with
safe_mode = 0 at t and t - 1 (a command of the plant's internal integrator is not the controller's;
from telemetry that says what each command was, `plant/command_source`, a held command, which
answered an earlier frame, is excluded alike) and no clamped command (|v_t| < 1 on the fitted actuators: the clamp is not linear). The last
`samples` such rows are used (all of them if fewer).

Solver. Columns of X are scaled to unit norm (so `rcond` is relative and the lags weigh alike),
then either
- "lstsq": `numpy.linalg.lstsq` (SVD; singular values below rcond * the largest are cut: the
  truncated pseudo-inverse), exact rank and condition number; or
- "normal": the normal equations X^T X by Cholesky with a ridge
  lambda = max(rcond^2, machine epsilon) * sigma_max^2: the smooth version of the same cut
  (directions with sigma >> rcond sigma_max are unchanged, weaker ones are damped), several times
  faster for the long-history fits (PAPYRUS, 18 lags: 3186 columns, 15000 samples: ~7 s on 2
  cores, 18-36 s when they are shared); rank is the effective rank
  sum sigma^2 / (sigma^2 + lambda), sigma_min an inverse-iteration estimate.
"auto" is "normal": LAPACK's SVD under a multi-threaded OpenBLAS is erratic on a busy machine
(1.5 s for a 1000 x 111 lstsq measured on 2 loaded cores, against ~0.01 s on one thread), the
normal equations are mostly GEMM. Both give the same C^ to ~1e-5 relative on the test telemetry.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from scipy import ndimage

from po4ao.common.transport.messages import APPLIED_SOURCES

log = logging.getLogger("po4ao.analysis")

DEFAULT_LAGS = 2
"""The paper's [o_t; o_(t-1)] case."""
MAX_LAGS = 18
"""The paper's longest history (section 5.2)."""
DEFAULT_SAMPLES = 15_000
"""Timesteps l of the paper's fit."""
DEFAULT_RCOND = 1e-6
"""Relative cut on the singular values of the column-normalised design matrix [-]."""
CLAMP = 1.0 - 1e-6
"""|v| at or above this counts as clamped (commands clamp to +-1)."""


def fully_illuminated(mask: np.ndarray, depth: int = 1) -> np.ndarray:
    """Fully illuminated actuators of a DM grid.

    Parameters
    ----------
    mask : (n, n) valid actuators (bool or 0/1), row-major order = the order of the actuator vectors
    depth : grid steps that must be valid around an actuator in all 8 directions (1: its 8 neighbours)

    Returns
    -------
    (n, n) bool: valid cells whose (2 depth + 1)^2 neighbourhood lies wholly on valid cells
    (cells off the grid count as not valid).
    """
    m = np.asarray(mask).astype(bool)
    if depth < 0:
        raise ValueError(f"depth must be >= 0, got {depth}")
    if depth == 0:
        return m.copy()
    return ndimage.binary_erosion(m, structure=np.ones((3, 3), bool), iterations=depth, border_value=0)


def interior_index(mask: np.ndarray, depth: int = 1) -> np.ndarray:
    """Indices, in the actuator vector (valid cells of `mask` in row-major order), of the fully
    illuminated actuators (`fully_illuminated`), ascending."""
    m = np.asarray(mask).astype(bool)
    return np.flatnonzero(fully_illuminated(m, depth)[m])


def central_actuator(mask: np.ndarray, actuators: np.ndarray) -> int:
    """Of `actuators` (indices in the actuator vector), the one nearest the grid centre (lowest index on ties)."""
    m = np.asarray(mask).astype(bool)
    rows, cols = np.nonzero(m)
    c = (np.asarray(m.shape) - 1) / 2
    r2 = (rows[actuators] - c[0]) ** 2 + (cols[actuators] - c[1]) ** 2
    return int(actuators[int(np.argmin(r2))])


def to_grid(values: np.ndarray, mask: np.ndarray, actuators: np.ndarray) -> np.ndarray:
    """Paint values of `actuators` (indices in the actuator vector) onto the DM grid; NaN elsewhere."""
    m = np.asarray(mask).astype(bool)
    flat = np.flatnonzero(m.ravel())[np.asarray(actuators)]
    out = np.full(m.size, np.nan)
    out[flat] = values
    return out.reshape(m.shape)


def select_rows(frame: np.ndarray, safe_mode: np.ndarray, command: np.ndarray, lags: int, start: int = 0,
                samples: int | None = DEFAULT_SAMPLES) -> tuple[np.ndarray, dict[str, int]]:
    """Timesteps usable for the fit (see the module doc): rows t >= start + max(lags - 1, 1) with
    consecutive frames over t - max(lags - 1, 1) .. t, safe_mode 0 at t and t - 1 and no clamped
    command at t; the last `samples` of them (None: all).

    Parameters
    ----------
    frame, safe_mode : (T,) series; command : (T, n) commands of the fitted actuators

    Returns
    -------
    rows (ascending int array), and counts: candidates, missing_frame, safe_mode, clamped (rows
    excluded for each reason; a row can have several), available, used.
    """
    frame = np.asarray(frame, np.int64)
    T = len(frame)
    m = max(lags - 1, 1)
    first = max(start + m, m)
    t = np.arange(first, T)
    counts = {"candidates": int(t.size)}
    if t.size == 0:
        return t, {**counts, "missing_frame": 0, "safe_mode": 0, "clamped": 0, "available": 0, "used": 0}
    brk = np.concatenate([[0], np.cumsum(np.diff(frame) != 1)])  # breaks up to row t
    gap = brk[t] != brk[t - m]
    sm = np.asarray(safe_mode) != 0
    safe = sm[t] | sm[t - 1]
    clamped = np.any(np.abs(np.asarray(command)[t]) >= CLAMP, axis=1) if np.asarray(command).size else np.zeros(t.size, bool)
    ok = ~(gap | safe | clamped)
    rows = t[ok]
    if samples is not None and rows.size > samples:
        rows = rows[-int(samples):]
    counts.update(missing_frame=int(gap.sum()), safe_mode=int(safe.sum()), clamped=int(clamped.sum()),
                  available=int(ok.sum()), used=int(rows.size))
    return rows, counts


def design(obs: np.ndarray, command: np.ndarray, rows: np.ndarray, leak: float, lags: int) -> tuple[np.ndarray, np.ndarray]:
    """X (l x lags n) = [o_t, o_(t-1), ..., o_(t-lags+1)] and Y (l x n) = v_t - leak v_(t-1) for t in `rows`, float64."""
    obs = np.asarray(obs)
    command = np.asarray(command)
    l, n = len(rows), obs.shape[1]
    X = np.empty((l, lags * n))
    for k in range(lags):
        X[:, k * n:(k + 1) * n] = obs[rows - k]
    Y = command[rows].astype(np.float64) - leak * command[rows - 1].astype(np.float64)
    return X, Y


@dataclass
class Fit:
    """Least-squares solution of X C^T = Y and its diagnostics."""

    C: np.ndarray
    """(n, lags n) control-law estimate."""
    solver: str
    rcond: float
    rank: float
    """Numerical rank (lstsq) or effective rank (normal) of the normalised design matrix [-]."""
    sigma_max: float
    sigma_min: float
    """Largest / smallest singular value of the column-normalised design matrix [-]."""
    relative_residual: float
    """||Y - X C^T||_F / ||Y||_F [-]."""

    @property
    def condition_number(self) -> float:
        return self.sigma_max / self.sigma_min if self.sigma_min > 0 else math.inf


def solve(X: np.ndarray, Y: np.ndarray, rcond: float = DEFAULT_RCOND, solver: str = "auto") -> Fit:
    """C^ = (X^+ Y)^T on column-normalised X (see the module doc for the two solvers)."""
    l, p = X.shape
    if solver == "auto":
        solver = "normal"
    if solver not in ("lstsq", "normal"):
        raise ValueError(f"unknown solver {solver!r} (auto, lstsq, normal)")
    if l == 0 or p == 0:
        return Fit(np.zeros((Y.shape[1], p)), solver, rcond, 0.0, 0.0, 0.0, math.nan)
    if solver == "lstsq":
        s = np.linalg.norm(X, axis=0)
        s = np.where(s > 0, s, 1.0)
        Z, _res, rank, sv = np.linalg.lstsq(X / s, Y, rcond=rcond)
        smax = float(sv[0]) if sv.size else 0.0
        smin = float(sv[-1]) if sv.size and sv.size == p else 0.0
        rank_f = float(rank)
    else:
        G = X.T @ X
        B = X.T @ Y
        s = np.sqrt(np.diag(G).copy())
        s = np.where(s > 0, s, 1.0)
        G /= s[:, None]
        G /= s[None, :]
        B /= s[:, None]
        lam_max = _power_max(G)
        if not lam_max > 0:  # all-zero measurements: nothing to fit
            return Fit(np.zeros((Y.shape[1], p)), solver, rcond, 0.0, 0.0, 0.0,
                       1.0 if np.any(Y) else math.nan)
        smax = math.sqrt(lam_max)
        lam = max(rcond * rcond, np.finfo(float).eps) * lam_max
        G[np.diag_indices(p)] += lam
        cf = scipy.linalg.cho_factor(G, lower=True, overwrite_a=True, check_finite=False)
        Z = scipy.linalg.cho_solve(cf, B, check_finite=False)
        Linv = scipy.linalg.solve_triangular(cf[0], np.eye(p), lower=True, check_finite=False)
        rank_f = float(p - lam * np.sum(Linv * Linv))  # trace G (G + lam)^-1
        mu_min = _inverse_min(cf, p)
        smin = math.sqrt(max(mu_min - lam, 0.0))
    C = (Z / s[:, None]).T
    ny = float(np.linalg.norm(Y))
    rel = float(np.linalg.norm(Y - X @ C.T) / ny) if ny > 0 else math.nan
    return Fit(C, solver, rcond, rank_f, smax, smin, rel)


def _power_max(G: np.ndarray, iters: int = 50) -> float:
    """Largest eigenvalue of a symmetric positive semi-definite matrix (power iteration)."""
    v = np.random.default_rng(0).standard_normal((G.shape[0],))
    lam = 0.0
    for _ in range(iters):
        w = G @ v
        nw = float(np.linalg.norm(w))
        if nw == 0:
            return 0.0
        lam_new = float(v @ w) / float(v @ v)
        v = w / nw
        if abs(lam_new - lam) <= 1e-6 * abs(lam_new):
            return lam_new
        lam = lam_new
    return max(lam, float(v @ (G @ v)))


def _inverse_min(cf: tuple[np.ndarray, bool], p: int, iters: int = 30) -> float:
    """Smallest eigenvalue of the Cholesky-factored matrix (inverse iteration, an estimate)."""
    v = np.random.default_rng(1).standard_normal(p)
    v /= np.linalg.norm(v)
    mu = 0.0
    for _ in range(iters):
        w = scipy.linalg.cho_solve(cf, v, check_finite=False)
        nw = float(np.linalg.norm(w))
        mu_new = float(v @ w)
        v = w / nw
        if mu and abs(mu_new - mu) <= 1e-4 * abs(mu_new):
            mu = mu_new
            break
        mu = mu_new
    return 1.0 / mu if mu > 0 else 0.0


@dataclass
class ControlLaw:
    """A controller's linear control-law estimate on the fully illuminated actuators."""

    fit: Fit
    lags: int
    leak: float
    actuators: np.ndarray
    """Indices in the actuator vector of the fitted (fully illuminated) actuators."""
    mask: np.ndarray
    """(n_grid, n_grid) valid actuators."""
    rows: dict[str, int]
    """Sample counts (`select_rows`)."""
    interior_depth: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def C(self) -> np.ndarray:
        return self.fit.C

    @property
    def n(self) -> int:
        return len(self.actuators)

    def block(self, k: int) -> np.ndarray:
        """The n x n block of lag k."""
        return self.C[:, k * self.n:(k + 1) * self.n]

    def lag_weights(self) -> np.ndarray:
        """W(k) = sum_ij C(i, k n + j)^2 / W(0), k = 0 .. lags - 1 (NaN when W(0) = 0)."""
        w = np.array([np.sum(self.block(k) ** 2) for k in range(self.lags)])
        return w / w[0] if w.size and w[0] > 0 else np.full(self.lags, np.nan)

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of the lag-0 block, sorted by real part (then imaginary)."""
        if self.n == 0:
            return np.zeros(0, complex)
        e = np.linalg.eigvals(self.block(0))
        return e[np.lexsort((e.imag, e.real))]

    def contribution(self, actuator: int, lag: int) -> np.ndarray:
        """Row of C^ for `actuator` (index in the actuator vector, a fitted one) in the block of `lag`,
        painted on the DM grid (NaN off the fitted actuators): the weight of each actuator's
        measurement of lag `lag` in the command of `actuator`."""
        where = np.flatnonzero(self.actuators == actuator)
        if where.size == 0:
            raise ValueError(f"actuator {actuator} is not among the {self.n} fitted (fully illuminated) actuators")
        return to_grid(self.block(lag)[where[0]], self.mask, self.actuators)

    def stats(self) -> dict[str, Any]:
        """The numbers of the analysis (JSON-ready after `compare.jsonable`)."""
        b0 = self.block(0) if self.n else np.zeros((0, 0))
        d = np.diag(b0)
        off = b0[~np.eye(self.n, dtype=bool)]
        later = self.C[:, self.n:]
        e = self.eigenvalues()
        f = self.fit
        return {
            "lags": self.lags,
            "leak": self.leak,
            "n_actuators": int(self.mask.astype(bool).sum()),
            "n_fully_illuminated": self.n,
            "interior_depth": self.interior_depth,
            "samples": self.rows.get("used", 0),
            "rows": dict(self.rows),
            "columns": int(self.C.shape[1]),
            "solver": f.solver,
            "rcond": f.rcond,
            "rank": f.rank,
            "sigma_max": f.sigma_max,
            "sigma_min": f.sigma_min,
            "condition_number": f.condition_number,
            "relative_residual": f.relative_residual,
            "lag0_diag_mean": float(d.mean()) if d.size else math.nan,
            "lag0_diag_std": float(d.std()) if d.size else math.nan,
            "lag0_offdiag_rms": float(np.sqrt(np.mean(off ** 2))) if off.size else math.nan,
            "lag_block_rms": [float(np.sqrt(np.mean(self.block(k) ** 2))) for k in range(self.lags)] if self.n else [],
            "lag_ge1_rms": float(np.sqrt(np.mean(later ** 2))) if later.size else None,
            "lag_weights": self.lag_weights().tolist(),
            "eigenvalues": {"real": e.real.tolist(), "imag": e.imag.tolist()},
            **self.extra,
        }


def estimate(obs: np.ndarray, command: np.ndarray, leak: float, mask: np.ndarray, *, lags: int = DEFAULT_LAGS,
             samples: int | None = DEFAULT_SAMPLES, frame: np.ndarray | None = None,
             safe_mode: np.ndarray | None = None, start: int = 0, actuators: np.ndarray | None = None,
             interior_depth: int = 1, rcond: float = DEFAULT_RCOND, solver: str = "auto") -> ControlLaw:
    """Estimate C^ from arrays.

    Parameters
    ----------
    obs, command : (T, n_act) o_t and v_t (all actuators, in the order of the mask's valid cells)
    leak : alpha in a_t = v_t - alpha v_(t-1)
    mask : (n, n) valid actuators of the DM grid
    lags : L, 1 .. 18 (2: [o_t; o_(t-1)])
    samples : timesteps l (the last usable ones; None: all)
    frame, safe_mode : (T,) frame numbers and safe-mode flags (default: consecutive, none)
    start : first row of the evaluation window
    actuators : indices in the actuator vector to fit (default: the fully illuminated ones)
    interior_depth : `fully_illuminated` depth when `actuators` is None
    rcond, solver : see `solve`
    """
    if not 1 <= lags <= MAX_LAGS:
        raise ValueError(f"lags must be in 1 .. {MAX_LAGS}, got {lags}")
    obs = np.asarray(obs)
    command = np.asarray(command)
    mask = np.asarray(mask).astype(bool)
    T, n_act = obs.shape
    if command.shape != obs.shape:
        raise ValueError(f"command {command.shape} and obs {obs.shape} differ")
    if int(mask.sum()) != n_act:
        raise ValueError(f"mask has {int(mask.sum())} valid actuators, obs has {n_act}")
    act = interior_index(mask, interior_depth) if actuators is None else np.asarray(actuators, np.int64)
    frame = np.arange(T) if frame is None else np.asarray(frame)
    safe_mode = np.zeros(T, np.uint8) if safe_mode is None else np.asarray(safe_mode)
    o, v = obs[:, act], command[:, act]
    rows, counts = select_rows(frame, safe_mode, v, lags, start, samples)
    X, Y = design(o, v, rows, leak, lags)
    fit = solve(X, Y, rcond, solver)
    return ControlLaw(fit, lags, float(leak), act, mask, counts, interior_depth)


def from_telemetry(t: Any, *, lags: int = DEFAULT_LAGS, samples: int | None = DEFAULT_SAMPLES,
                   interior_depth: int = 1, rcond: float = DEFAULT_RCOND, solver: str = "auto",
                   arrays: dict[str, np.ndarray] | None = None) -> ControlLaw:
    """Estimate C^ over the evaluation window of a loaded `Telemetry` (leak from its config).

    `arrays` may hold already-read 'obs', 'command' and 'mask' (to fit several lags from one read).
    """
    a = arrays if arrays is not None else read_arrays(t)
    leak = float(t.config().control.leak)
    return estimate(a["obs"], a["command"], leak, a["mask"], lags=lags, samples=samples,
                    frame=t.series["frame"], safe_mode=not_own_command(t), start=t.stats_from,
                    interior_depth=interior_depth, rcond=rcond, solver=solver)


def not_own_command(t: Any) -> np.ndarray:
    """(T,) bool: frames whose command was not the controller's answer to that frame: safe mode, and,
    where the telemetry has `command_source`, a held command (a missed tick, a dropped command)."""
    out = np.asarray(t.series["safe_mode"]) != 0
    if "command_source" in t.series:
        out = out | (np.asarray(t.series["command_source"]) == APPLIED_SOURCES.index("held"))
    return out


def read_arrays(t: Any) -> dict[str, np.ndarray]:
    """obs, command (T, n_act) and mask (n, n) of a telemetry file."""
    import h5py

    with h5py.File(t.path, "r") as f:
        p, c = f["plant"], f["calibration"]
        return {"obs": p["obs"][()], "command": p["command"][()], "mask": c["mask"][()].astype(bool)}


def fit_all(runs: dict[str, Any], *, lags: int = DEFAULT_LAGS, weight_lags: int | None = None,
            samples: int | None = DEFAULT_SAMPLES, interior_depth: int = 1, rcond: float = DEFAULT_RCOND,
            solver: str = "auto") -> tuple[dict[str, ControlLaw], dict[str, ControlLaw], dict[str, str]]:
    """Fit every run of {label: Telemetry}: the `lags` estimate and, when `weight_lags` differs, a
    second (longer) one for the lag weights W(k).

    Returns
    -------
    laws {label: ControlLaw with `lags`}, weight_laws {label: ControlLaw with `weight_lags` (the same
    object when equal)}, skipped {label: why} (files without obs/command/mask, or a failed fit).
    """
    laws: dict[str, ControlLaw] = {}
    wlaws: dict[str, ControlLaw] = {}
    skipped: dict[str, str] = {}
    wl = lags if weight_lags is None else weight_lags
    for label, t in runs.items():
        try:
            a = read_arrays(t)
            kw: dict[str, Any] = dict(samples=samples, interior_depth=interior_depth, rcond=rcond, solver=solver, arrays=a)
            laws[label] = from_telemetry(t, lags=lags, **kw)
            wlaws[label] = laws[label] if wl == lags else from_telemetry(t, lags=wl, **kw)
        except (KeyError, ValueError, np.linalg.LinAlgError) as exc:
            log.warning("%s: no control-law estimate (%s)", label, exc)
            skipped[label] = f"{type(exc).__name__}: {exc}"
            laws.pop(label, None)
    return laws, wlaws, skipped


def summary(law: ControlLaw, weight_law: ControlLaw | None = None) -> dict[str, Any]:
    """`law.stats()` plus, when a separate longer fit exists, its lag weights under "lag_weights_fit"."""
    out = law.stats()
    if weight_law is not None and weight_law is not law:
        f = weight_law.fit
        out["lag_weights_fit"] = {"lags": weight_law.lags, "lag_weights": weight_law.lag_weights().tolist(),
                                  "samples": weight_law.rows.get("used", 0), "columns": int(weight_law.C.shape[1]),
                                  "solver": f.solver, "rank": f.rank, "condition_number": f.condition_number,
                                  "relative_residual": f.relative_residual}
    return out
