"""The linear control-law estimate C^ = H^s H^+ (po4ao.analysis.control_law, paper section 5), on
real plant telemetry of an integrator and on synthetic data from a known two-lag linear law."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from po4ao.analysis import control_law as cl
from po4ao.analysis import load
from po4ao.common import config as config_mod
from po4ao.common.geometry import DMGeometry

GAIN, LEAK = 0.5, 0.99
FRAMES, STATS_FROM = 4000, 1000
PO4AO_PLANT = Path(sys.executable).with_name("po4ao-plant")


@pytest.fixture(scope="module")
def integrator_h5(tmp_path_factory) -> Path:
    """Real tiny-plant telemetry (9x9 DM, 69 actuators) of the internal integrator at gain 0.5, leak 0.99."""
    path = tmp_path_factory.mktemp("law") / "integrator.h5"
    cmd = [str(PO4AO_PLANT), "--standalone", "--scenario", "tiny", "--frames", str(FRAMES), "--stats-from",
           str(STATS_FROM), "--set", f"control.gain={GAIN}", "--telemetry", str(path), "--no-progress"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    return path


# --- fully illuminated actuators --------------------------------------------------------------------

def test_fully_illuminated_rule_on_the_papyrus_mask():
    """PAPYRUS' 17x17 grid with 241 actuators: 177 have their 8 neighbours valid (the rule, depth 1);
    the paper's 124 (selected from the on-sky pupil illumination, not given) lies between this and
    depth 2 (121 actuators, the nearest)."""
    cfg = config_mod.load("papyrus-night2-vega")
    mask = DMGeometry(cfg.dm.n_act_across, cfg.dm.n_valid).mask
    assert mask.shape == (17, 17) and mask.sum() == 241
    inner = cl.fully_illuminated(mask)
    assert inner.sum() == 177
    assert cl.fully_illuminated(mask, depth=2).sum() == 121
    assert np.array_equal(cl.fully_illuminated(mask, depth=0), mask)
    # the rule itself, cell by cell
    m = np.pad(mask, 1)
    for r, c in zip(*np.nonzero(mask)):
        assert inner[r, c] == bool(m[r:r + 3, c:c + 3].all())
    idx = cl.interior_index(mask)
    assert len(idx) == 177 and np.all(np.diff(idx) > 0) and idx.max() < 241
    # indices in the actuator vector (row-major over the valid cells) point at the interior cells
    assert np.array_equal(np.flatnonzero(mask.ravel())[idx], np.flatnonzero(inner.ravel()))
    centre = cl.central_actuator(mask, idx)
    assert np.flatnonzero(mask.ravel())[centre] == 8 * 17 + 8  # grid cell (8, 8)


def test_fully_illuminated_on_the_tiny_telemetry_mask(integrator_h5):
    with h5py.File(integrator_h5, "r") as f:
        mask = f["calibration"]["mask"][()].astype(bool)
    assert mask.shape == (9, 9) and mask.sum() == 69
    assert np.array_equal(mask, DMGeometry(9, 69).mask)
    assert cl.fully_illuminated(mask).sum() == 37


# --- real integrator telemetry ----------------------------------------------------------------------

@pytest.mark.parametrize("lags", [2, 4])
def test_integrator_telemetry_recovers_minus_gain_on_the_diagonal(integrator_h5, lags):
    t = load(integrator_h5)
    assert t.config().control.leak == pytest.approx(LEAK) and t.config().control.gain == pytest.approx(GAIN)
    law = cl.from_telemetry(t, lags=lags)
    s = law.stats()
    assert s["n_fully_illuminated"] == 37 and s["n_actuators"] == 69
    assert law.C.shape == (37, lags * 37)
    # every row of the evaluation window but the first max(lags - 1, 1) (need o_(t-k) and v_(t-1))
    assert s["samples"] == FRAMES - STATS_FROM - max(lags - 1, 1)
    assert s["rows"]["safe_mode"] == s["rows"]["missing_frame"] == s["rows"]["clamped"] == 0
    d = np.diag(law.block(0))
    assert np.all(np.abs(d + GAIN) <= 0.05 * GAIN)  # the 5 % of the brief, on every actuator
    assert np.all(np.abs(d + GAIN) <= 1e-4 * GAIN)  # in fact exact to float32 telemetry precision
    assert s["lag0_diag_mean"] == pytest.approx(-GAIN, rel=1e-4)
    assert s["lag0_diag_std"] <= 1e-4 * GAIN
    off = law.block(0)[~np.eye(37, dtype=bool)]
    assert np.max(np.abs(off)) <= 1e-3 * GAIN and s["lag0_offdiag_rms"] <= 1e-4 * GAIN
    assert np.max(np.abs(law.C[:, 37:])) <= 1e-3 * GAIN and s["lag_ge1_rms"] <= 1e-4 * GAIN
    w = law.lag_weights()
    assert w[0] == 1.0 and np.all(w[1:] <= 1e-6)
    e = law.eigenvalues()
    assert np.allclose(e.real, -GAIN, atol=1e-3 * GAIN) and np.allclose(e.imag, 0, atol=1e-3 * GAIN)
    assert s["relative_residual"] < 1e-4
    assert s["rank"] == pytest.approx(lags * 37, abs=0.01)  # full rank on the interior actuators
    # contribution map of the centre actuator: -g at itself, ~0 elsewhere and at lag 1
    a = cl.central_actuator(law.mask, law.actuators)
    m0, m1 = law.contribution(a, 0), law.contribution(a, 1)
    r, c = np.nonzero(law.mask)
    assert m0[r[a], c[a]] == pytest.approx(-GAIN, rel=1e-4)
    assert np.nansum(np.abs(m0)) == pytest.approx(GAIN, rel=1e-3)
    assert np.nanmax(np.abs(m1)) <= 1e-3 * GAIN
    assert np.isnan(m0).sum() == 81 - 37


def test_integrator_telemetry_the_two_solvers_agree(integrator_h5):
    t = load(integrator_h5)
    a = cl.read_arrays(t)
    x = cl.from_telemetry(t, lags=3, arrays=a, solver="lstsq")
    y = cl.from_telemetry(t, lags=3, arrays=a, solver="normal")
    assert x.fit.solver == "lstsq" and y.fit.solver == "normal"
    assert np.max(np.abs(x.C - y.C)) <= 1e-5 * GAIN
    assert x.fit.condition_number == pytest.approx(y.fit.condition_number, rel=0.05)


def test_all_actuators_are_rank_deficient_but_the_fit_stays_finite(integrator_h5):
    """On all 69 actuators the obs live in the 60 controlled modes: H has rank 60 per lag; the
    truncated pseudo-inverse still returns the integrator on the controlled subspace."""
    t = load(integrator_h5)
    a = cl.read_arrays(t)
    law = cl.estimate(a["obs"], a["command"], LEAK, a["mask"], lags=1, actuators=np.arange(69),
                      start=t.stats_from, solver="lstsq")
    assert law.fit.rank == 60
    assert np.all(np.isfinite(law.C))
    # C^ restricted to the controlled subspace P (projector on the obs' span) is -g P
    o = a["obs"][t.stats_from:].astype(float)
    u, sv, _ = np.linalg.svd(o.T, full_matrices=False)
    P = u[:, :60] @ u[:, :60].T
    assert np.allclose(law.C @ P, -GAIN * P, atol=1e-3 * GAIN)


# --- synthetic linear controllers --------------------------------------------------------------------

def _correlated_obs(rng, T, mask, rho=0.95, scale=1e-3):
    """o_t: an AR(1) process in time (correlation rho per frame) of spatially smoothed white noise on
    the DM grid, ~`scale` rms (small enough that the leaky sum of the commands never clamps)."""
    from scipy import ndimage

    n = mask.shape[0]
    white = rng.standard_normal((T, n, n))
    smooth = ndimage.uniform_filter(white, size=(1, 3, 3), mode="constant")
    x = (smooth + 0.2 * white)[:, mask]  # (a box filter alone can be singular on a small grid)
    o = np.empty_like(x)
    o[0] = x[0]
    for t in range(1, T):
        o[t] = rho * o[t - 1] + np.sqrt(1 - rho ** 2) * x[t]
    return scale * o / o.std()


def _neighbours(mask):
    """(n_act, n_act) adjacency of 4-neighbours on the grid."""
    pos = np.argwhere(mask)
    d = np.abs(pos[:, None, :] - pos[None, :, :]).sum(-1)
    return (d == 1).astype(float)


def _simulate(A, B, o, leak, noise=0.0, rng=None, clip=False):
    """v_t = leak v_(t-1) + A o_t + B o_(t-1) (+ noise; clamped to +-1 if `clip`), from v_(-1) = 0, o_(-1) = 0."""
    T, n = o.shape
    v = np.zeros((T, n))
    prev_o, prev_v = np.zeros(n), np.zeros(n)
    for t in range(T):
        a = A @ o[t] + B @ prev_o
        if noise:
            a = a + noise * rng.standard_normal(n)
        v[t] = leak * prev_v + a
        if clip:
            np.clip(v[t], -1.0, 1.0, out=v[t])
        prev_o, prev_v = o[t], v[t]
    return v


@pytest.fixture(scope="module")
def two_lag():
    rng = np.random.default_rng(3)
    mask = DMGeometry(9, 69).mask
    n = int(mask.sum())
    A = -0.4 * np.eye(n) + 0.05 * _neighbours(mask) + 0.01 * rng.standard_normal((n, n))
    B = 0.2 * np.eye(n) - 0.03 * _neighbours(mask)
    o = _correlated_obs(rng, 6000, mask)
    v = _simulate(A, B, o, LEAK, noise=1e-6, rng=rng)  # ~0.3 % of |a|
    return mask, A, B, o.astype(np.float32), v.astype(np.float32)


def _rel(x, y):
    return float(np.linalg.norm(x - y) / np.linalg.norm(y))


@pytest.mark.parametrize("solver", ["lstsq", "normal"])
def test_known_two_lag_law_is_recovered(two_lag, solver):
    mask, A, B, o, v = two_lag
    n = A.shape[0]
    law = cl.estimate(o, v, LEAK, mask, lags=2, actuators=np.arange(n), samples=None, solver=solver)
    assert law.fit.solver == solver and law.rows["used"] == 6000 - 1
    assert _rel(law.block(0), A) < 0.02
    assert _rel(law.block(1), B) < 0.02
    assert law.stats()["lag0_diag_mean"] == pytest.approx(np.mean(np.diag(A)), rel=0.01)
    # W(1) = |B|^2 / |A|^2
    assert law.lag_weights()[1] == pytest.approx(np.sum(B ** 2) / np.sum(A ** 2), rel=0.03)


def test_known_two_lag_law_has_no_weight_beyond_lag_one(two_lag):
    mask, A, B, o, v = two_lag
    n = A.shape[0]
    law = cl.estimate(o, v, LEAK, mask, lags=4, actuators=np.arange(n), samples=None)
    w = law.lag_weights()
    assert len(w) == 4 and w[0] == 1.0
    assert w[1] == pytest.approx(np.sum(B ** 2) / np.sum(A ** 2), rel=0.05)
    assert np.all(w[2:] < 1e-3 * w[1])
    assert _rel(law.block(0), A) < 0.03 and _rel(law.block(1), B) < 0.03
    s = law.stats()
    assert len(s["lag_block_rms"]) == 4 and s["lag_block_rms"][2] < 0.02 * s["lag_block_rms"][1]


def test_samples_default_takes_the_last_15000_or_all():
    rng = np.random.default_rng(0)
    mask = np.ones((4, 4), bool)
    o = rng.standard_normal((20_000, 16)) * 0.01
    v = _simulate(-0.3 * np.eye(16), np.zeros((16, 16)), o, LEAK)
    law = cl.estimate(o, v, LEAK, mask, lags=2)
    assert law.rows["used"] == cl.DEFAULT_SAMPLES == 15_000 and law.n == 4  # the 2x2 interior of a 4x4 grid
    assert np.allclose(law.block(0), -0.3 * np.eye(4), atol=1e-6)
    law = cl.estimate(o[:3000], v[:3000], LEAK, mask, lags=2, samples=100_000)
    assert law.rows["used"] == 2999


def test_safe_mode_missing_frames_and_clamped_commands_are_excluded():
    """Rows of another law (safe mode), windows across a missing frame and clamped commands would
    spoil the estimate if they were used."""
    rng = np.random.default_rng(1)
    mask = np.ones((5, 5), bool)
    n = 25
    A, B = -0.5 * np.eye(n) + 0.02 * _neighbours(mask), 0.1 * np.eye(n)
    # two recordings with 7 frames lost between them: a window across the gap mixes them
    o1, o2 = _correlated_obs(rng, 2500, mask), _correlated_obs(rng, 2500, mask)
    o2[500, 3] += 50.0  # a spike: the command of actuator 3 clamps at row 3000
    o = np.concatenate([o1, o2])
    v = np.concatenate([_simulate(A, B, o1, LEAK, clip=True), _simulate(A, B, o2, LEAK, clip=True)])
    assert v[3000, 3] == -1.0
    frame = np.arange(5000)
    frame[2500:] += 7
    safe = np.zeros(5000, np.uint8)
    safe[1000:1200] = 1
    v[1000:1200] += 1e-3 * rng.standard_normal((200, n))  # the safe-mode law is something else
    law = cl.estimate(o, v, LEAK, mask, lags=3, actuators=np.arange(n), frame=frame, safe_mode=safe, samples=None)
    r = law.rows
    assert r["missing_frame"] == 2 and 1 <= r["clamped"] <= 3 and r["safe_mode"] == 201
    assert r["used"] == r["available"] < 5000 - 2
    assert _rel(law.block(0), A) < 1e-4 and _rel(law.block(1), B) < 1e-4
    assert np.max(np.abs(law.block(2))) < 1e-4


def test_held_commands_are_excluded_like_safe_mode():
    """A held command (a missed tick, a dropped command) answers an earlier frame, not o_t: the fit
    from telemetry leaves those frames out, as it does safe mode; the standalone loop's 'safe' source
    (its integrator is the controller) is not excluded."""
    from types import SimpleNamespace

    safe = np.zeros(8, np.uint8)
    safe[1] = 1
    src = np.array([0, 2, 0, 1, 1, 0, 2, 0], np.uint8)  # actor, safe, actor, held, held, actor, standalone, actor
    t = SimpleNamespace(series={"safe_mode": safe, "command_source": src})
    assert list(cl.not_own_command(t)) == [False, True, False, True, True, False, False, False]
    assert list(cl.not_own_command(SimpleNamespace(series={"safe_mode": safe}))) == [False, True] + [False] * 6


def test_interior_restriction_of_a_local_law():
    """A purely local (diagonal) two-lag law is recovered on the fully illuminated actuators."""
    rng = np.random.default_rng(2)
    mask = DMGeometry(9, 69).mask
    g = rng.uniform(0.3, 0.6, 69)
    A, B = -np.diag(g), 0.4 * np.diag(g)
    o = _correlated_obs(rng, 4000, mask)
    v = _simulate(A, B, o, LEAK)
    law = cl.estimate(o, v, LEAK, mask, lags=2)
    idx = cl.interior_index(mask)
    assert np.array_equal(law.actuators, idx)
    assert np.allclose(law.block(0), A[np.ix_(idx, idx)], atol=1e-8)
    assert np.allclose(law.block(1), B[np.ix_(idx, idx)], atol=1e-8)
    e = law.eigenvalues()
    assert np.allclose(np.sort(e.real), np.sort(-g[idx]), atol=1e-8)


def test_bad_arguments():
    o = np.zeros((100, 4))
    with pytest.raises(ValueError, match="lags"):
        cl.estimate(o, o, LEAK, np.ones((2, 2)), lags=0)
    with pytest.raises(ValueError, match="lags"):
        cl.estimate(o, o, LEAK, np.ones((2, 2)), lags=cl.MAX_LAGS + 1)
    with pytest.raises(ValueError, match="mask"):
        cl.estimate(o, o, LEAK, np.ones((3, 3)), lags=2)
