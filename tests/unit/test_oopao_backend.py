"""The OOPAO-backed plant (`plant.backend = "oopao"`): each unit mapping, the closed loop, the service.

One small OOPAO model (24-sample pupil, 7x7 DM of 37 actuators, 12x12 pyramid, 30 controlled KL
modes) is built once for the module (~5 s: KL basis and interaction matrix); each test then costs
under a second, except the closed loop (~3 s) and the service run (~2 s).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

pytest.importorskip("OOPAO", reason="the OOPAO backend needs OOPAO: pip install 'po4ao[oopao]'")

from po4ao.common import config as config_mod  # noqa: E402
from po4ao.common.config import BusConfig  # noqa: E402
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork  # noqa: E402
from po4ao.common.transport.keys import Keys  # noqa: E402
from po4ao.common.transport.messages import Calibration as CalibrationMsg  # noqa: E402
from po4ao.common.transport.messages import Cmd, Obs, decode, encode
from po4ao.plant.backends import build_system  # noqa: E402
from po4ao.plant.oopao import OOPAOSystem, config_for, geometry_of  # noqa: E402
from po4ao.plant.options import PlantOptions  # noqa: E402
from po4ao.plant.service import PlantService  # noqa: E402
from po4ao.plant.sim.dm import DeformableMirror  # noqa: E402
from po4ao.plant.stepper import SystemStepper, run_standalone  # noqa: E402

SMALL = ("telescope.n_pupil_px=24", "wfs.n_sub=12", "dm.n_act_across=7", "dm.n_valid=37", "dm.pupil_pitches=6.0",
         "control.n_controlled_modes=30", 'plant.backend="oopao"')


@pytest.fixture(scope="module")
def system() -> OOPAOSystem:
    return build_system(config_mod.load("tiny", list(SMALL)))


def test_the_config_picks_the_backend(system):
    assert isinstance(system, OOPAOSystem)
    with pytest.raises(config_mod.ConfigError, match="plant.backend"):
        config_mod.load("tiny", ['plant.backend="yao"'])


def test_dm_command_units_map_to_oopao_coefficients_in_metres_and_back(system):
    """A command of c [command units] on actuator k is OOPAO coefficient c * stroke_m [m] on that
    actuator, and gives the same optical path as the native plant's DM (same pitch, coupling, stroke)."""
    dm, g = system.dm, system.geometry
    k = int(np.argmax(g.positions[:, 0] + 0.01 * g.positions[:, 1]))  # the right-most actuator
    v = np.zeros(g.n_valid)
    v[k] = 0.5
    coefs = dm.to_coefs(v)
    assert coefs[dm.order[k]] == pytest.approx(0.5 * system.cfg.dm.stroke_m) and np.count_nonzero(coefs) == 1
    w = np.random.default_rng(0).uniform(-1, 1, g.n_valid)
    np.testing.assert_allclose(dm.to_command(dm.to_coefs(w)), w)
    # the same shape as the native DM's for a random command (the actuator grid's x is the pupil's columns)
    native = DeformableMirror(g, system.pupil, system.cfg.dm.pupil_pitches, system.cfg.dm.coupling, system.cfg.dm.stroke_m)
    m = system.pupil.mask
    ours = system.mode_opd(w[:, None])[:, 0]
    theirs = native.opd(w)[m]
    assert np.corrcoef(ours, theirs)[0, 1] > 0.95
    assert np.std(ours) == pytest.approx(np.std(theirs), rel=0.2)
    # and the modes are 1 nm rms of optical path each
    opd = system.mode_opd(system.calibration.modal_basis[:, :5])
    np.testing.assert_allclose(np.std(opd, axis=0), 1e-9, rtol=1e-6)


def test_wfs_signal_of_a_known_tilt_has_the_sign_and_scale_the_reconstructor_expects(system):
    """A 20 nm rms tilt (x) of optical path: o = C (s - s_ref) is the DM command of that tilt's
    controlled part (positive, to be subtracted by the integrator), within the pyramid's linearity."""
    xx = system.pupil.coords[0]
    m = system.pupil.mask
    tilt = np.where(m, xx - xx[m].mean(), 0.0)
    tilt *= 20e-9 / np.std(tilt[m])
    expected = system.modal_coefficients(tilt, system.calibration.n_controlled)  # [nm]
    assert np.abs(expected).max() > 15  # mostly one or two modes
    s = system.measure(tilt, noise=False)
    o = system.reconstruct(s)
    got = system.calibration.modal_reconstructor @ (s - system.calibration.reference_slopes)
    big = np.abs(expected) > 2
    np.testing.assert_allclose(got[big], expected[big], rtol=0.15)
    np.testing.assert_allclose(np.sign(got[big]), np.sign(expected[big]))
    # o is that modal content as a DM command
    np.testing.assert_allclose(o, system.calibration.controlled_basis @ got, atol=1e-12)


def test_oopao_interaction_matrix_is_the_plants_own_push_pull_calibration(system):
    native = system.calibrate_native()
    np.testing.assert_allclose(system.calibration.interaction_matrix, native.interaction_matrix, rtol=1e-5,
                               atol=1e-6 * np.abs(native.interaction_matrix).max())


def test_a_command_computed_from_frame_t_shapes_frame_t_plus_d(system):
    """Frames with a command impulse answering frame 3 and with none differ first at frame 3 + d, by
    the DM shape of the impulse; step_ahead + queue give the same frames as step."""
    d = system.delay
    assert d == 2
    kick = 0.01 * system.calibration.modal_basis[:, 2] / np.abs(system.calibration.modal_basis[:, 2]).max()
    runs = []
    for impulse, ahead in ((False, False), (True, False), (True, True)):
        system.reset(5)
        maps = [system.last_residual.copy()]
        for t in range(6):
            v = kick if impulse and t == 3 else np.zeros(system.geometry.n_valid)
            if ahead:
                system.step_ahead()
                system.queue(v)
            else:
                system.step(v)
            maps.append(system.last_residual.copy())
        runs.append(maps)
    flat, kicked, ahead = runs
    for t in range(3 + d):
        np.testing.assert_array_equal(flat[t], kicked[t])
    shape = np.zeros_like(flat[0])
    shape[system.pupil.mask] = system.mode_opd(kick[:, None])[:, 0]
    np.testing.assert_allclose(kicked[3 + d] - flat[3 + d], shape, atol=1e-12)
    for a, b in zip(kicked, ahead):
        np.testing.assert_array_equal(a, b)


def test_standalone_loop_closes(system):
    s = run_standalone(system.cfg, 400, progress=False, system=system)
    assert s["residual_nm_rms"] < 0.35 * s["open_loop_nm_rms"], s
    assert s["oracle_nm_rms"] < s["residual_nm_rms"]
    assert 0.0 < s["strehl_1450"] <= 1.0


def test_user_objects_give_the_same_config_and_geometry(system):
    """`serve`'s path: a config rebuilt from the OOPAO objects is the one they were built from."""
    oo = system.oopao
    cfg = config_for(config_mod.load("nominal"), tel=oo["tel"], atm=oo["atm"], dm=oo["dm"], wfs=oo["wfs"],
                     loop={"delay_frames": 3})
    c = system.cfg
    assert (cfg.telescope.n_pupil_px, cfg.dm.n_act_across, cfg.dm.n_valid, cfg.wfs.n_sub) == (24, 7, 37, 12)
    assert cfg.dm.pupil_pitches == pytest.approx(c.dm.pupil_pitches) and cfg.loop.delay_frames == 3
    assert cfg.atmosphere.r0_m == pytest.approx(c.atmosphere.r0_m) and cfg.loop.loop_hz == pytest.approx(c.loop.loop_hz)
    geometry, order = geometry_of(oo["dm"])
    assert geometry == system.geometry and np.array_equal(order, np.arange(37))


def test_plant_service_over_the_fake_bus_closes_the_loop_with_an_actor(system):
    """Lockstep service on the OOPAO plant, an integrator actor over the in-process bus: every frame
    is the actor's, each Obs says the command the DM took, the calibration travels, the loop closes."""
    loop, frames = "oopao", 200
    net = FakeNetwork()
    keys = Keys(loop)
    plant_bus = FakeBus(net, role="plant", cfg=BusConfig(loop=loop))
    actor_bus = FakeBus(net, role="actor", cfg=BusConfig(loop=loop))
    n_act, g = system.geometry.n_valid, system.cfg.control.gain
    pub = actor_bus.publisher(keys.cmd, kind="latest")
    sent: dict[int, np.ndarray] = {}
    seen: list[Obs] = []

    def answer(sample) -> None:
        o = decode(sample.payload, Obs, loop=loop, n_act=n_act)
        seen.append(o)
        v = np.clip(0.99 * o.applied_command - g * o.obs, -1, 1).astype(np.float32)
        sent[o.frame] = v
        pub.put(encode(Cmd(loop=loop, session=actor_bus.zid, frame=o.frame, command=v, policy_version=0, controller="integrator")))

    actor_bus.subscribe_callback(keys.obs, answer)
    token = actor_bus.liveliness_token(keys.alive_token("actor", actor_bus.zid))
    stepper = SystemStepper(system, frames=frames, stats_from=100)
    service = PlantService(stepper, plant_bus, keys, PlantOptions(frames=frames, wait_actor=5.0))
    done = threading.Event()
    result: dict = {}
    worker = threading.Thread(target=lambda: (result.update(service.run()), done.set()), daemon=True)
    worker.start()
    assert done.wait(120), "the service did not finish"
    cal = decode(actor_bus.get(keys.calibration)[0], CalibrationMsg, loop=loop)
    token.close()
    assert result["cmd_frames"] == frames and result["safe_mode_frames"] == 0
    assert [o.frame for o in seen] == list(range(len(seen)))
    for o in seen[1:]:
        np.testing.assert_array_equal(o.applied_command, sent[o.frame - 1])
        assert o.applied_source == "actor" and o.applied_frame == o.frame - 1
    assert result["residual_nm_rms"] < 0.35 * result["open_loop_nm_rms"]
    np.testing.assert_allclose(cal.modal_basis, system.calibration.modal_basis.astype(np.float32))
    assert cal.n_controlled == 30 and cal.delay_frames == 2
