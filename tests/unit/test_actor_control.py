"""The actor's side of the control protocol (po4ao.actor.switching): controller switches at the
episode boundaries of the runner in the loop, with every row counted once and PO4AO's weights kept
flowing; the operator's gain / leak / warm-up / hold, in effect at the boundary and not before; bad
requests refused with their reason and no effect; and the wiring on the fake bus (the actor's
control queryable, trust, its counters in the status)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from po4ao.actor.build import make_runner
from po4ao.actor.episodes import EpisodeRunner
from po4ao.actor.options import ActorOptions
from po4ao.actor.runner import Runner
from po4ao.actor.switching import SwitchingRunner
from po4ao.common import config as config_mod
from po4ao.common.config import BusConfig
from po4ao.common.control.integrator import integrator_step
from po4ao.common.control.networks import Policy, modal_projection
from po4ao.common.transport import messages as m
from po4ao.common.transport.control_link import ControlClient, ControlRefused
from po4ao.common.transport.fakebus import FakeBus, FakeNetwork
from po4ao.common.transport.keys import Keys

N = 5
MASK = np.ones((N, N), bool)
N_ACT = N * N
N_CONTROLLED = N_ACT - 3
BASIS = np.linalg.qr(np.random.default_rng(0).standard_normal((N_ACT, N_ACT)))[0]
T, K = 8, 2  # episode frames, history
GAIN, LEAK = 0.4, 0.99
LOOP = "ctl"


def _cfg(**po4ao) -> config_mod.Config:
    cfg = config_mod.Config()
    cfg.control.gain, cfg.control.leak = GAIN, LEAK
    hp = cfg.po4ao
    hp.episode_frames, hp.warmup_episodes, hp.warmup_noise, hp.history, hp.filters = T, 1, 0.0, K, 4
    hp.guard_factor, hp.guard_frames, hp.guard_reference_episodes = 1e30, 3, 3
    for k, v in po4ao.items():
        setattr(hp, k, v)
    return cfg


def _policy(runner: EpisodeRunner, seed: int) -> Policy:
    torch.manual_seed(seed)
    pol = Policy(runner.arch, modal_projection(BASIS, N_CONTROLLED))
    with torch.no_grad():
        pol.net[0].bias.normal_(0.0, 0.1)
        pol.net[2].bias.normal_(0.0, 0.1)
    pol.obs_scale.fill_(0.02)
    pol.act_scale.fill_(0.01)
    return pol.eval()


def _switching(controller: str, cfg: config_mod.Config) -> SwitchingRunner:
    first = make_runner(controller, cfg, MASK, BASIS, N_CONTROLLED)
    return SwitchingRunner(first, controller, lambda name: make_runner(name, cfg, MASK, BASIS, N_CONTROLLED), cfg,
                           learning=controller == "po4ao", background=False)


def _req(action: str, **kw) -> m.ControlRequest:
    return m.ControlRequest(loop=LOOP, session="c0nsole", service="actor", action=action, **kw)


class Dm:
    """The plant's side: Obs t carries the command the DM took after frame t-1 (every answer taken)."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.c = np.zeros(N_ACT, np.float32)
        self.frame = 0

    def obs(self) -> m.Obs:
        o = (0.02 * self.rng.standard_normal(N_ACT)).astype(np.float32)
        t = self.frame
        return m.Obs(loop=LOOP, session="p1", frame=t, obs=o, residual_nm=1.0, safe_mode=False,
                     applied_command=self.c.copy(), applied_source="actor" if t else "none", applied_frame=t - 1)

    def take(self, v: np.ndarray) -> None:
        self.c = np.clip(np.asarray(v, np.float32), -1, 1)
        self.frame += 1


def _frame(runner, dm: Dm) -> tuple[m.Obs, np.ndarray, str, int]:
    obs = dm.obs()
    v = runner.step(obs)
    who, version = runner.answered_by, runner.answered_version
    runner.prepare_next()
    dm.take(v)
    return obs, v, who, version


# ---------------------------------------------------------------------------------------------
# Switching


def test_po4ao_to_integrator_and_back_at_boundaries_with_every_row_counted_once():
    cfg = _cfg()
    sw = _switching("po4ao", cfg)
    po4ao = sw.runner("po4ao")
    assert isinstance(sw, Runner) and isinstance(po4ao, Runner)
    dm = Dm()
    log, chunks = [], []
    for t in range(40):
        if t == 3:
            eff, _ = sw.handle(_req("controller", controller="integrator"))
            assert eff == "episode boundary"
        if t == 10:  # weights while the integrator is in the loop: PO4AO's runner keeps them for its boundary
            assert sw.offer_policy(_policy(po4ao, 1), 1) and sw.offer_policy(_policy(po4ao, 2), 2)
            assert po4ao.waiting_version == 2 and sw.policy_version == 0
        if t == 11:
            assert sw.handle(_req("controller", controller="po4ao"))[0] == "episode boundary"
        obs, v, who, version = _frame(sw, dm)
        log.append((obs, v, who, version, sw.in_loop))
        while (c := sw.take_finished()) is not None:
            chunks.append(c)
    sw.finish()
    while (c := sw.take_finished()) is not None:
        chunks.append(c)

    # po4ao's episode 0 (frames 0..7), the integrator's (8..15), po4ao again from 16 (its boundary
    # is the integrator's: 8 answered frames)
    assert [e[4] for e in log] == ["po4ao"] * 8 + ["integrator"] * 8 + ["po4ao"] * 24
    assert sw.switches == 2 and sw.last_switch == (16, 2, "integrator", "po4ao")
    # the integrator's frames are its law, from the DM's command
    for obs, v, who, version, _ in log[8:16]:
        want = integrator_step(obs.applied_command.astype(float), obs.obs.astype(float), GAIN, LEAK)
        np.testing.assert_array_equal(v, want)
        assert (who, version) == ("integrator", 0)
    # back in the loop, PO4AO's history refills (k + 1 frames) and the newest weights answer
    assert [(e[2], e[3]) for e in log[16:19]] == [("integrator", 0), ("integrator", 0), ("po4ao", 2)]
    assert all((e[2], e[3]) == ("po4ao", 2) for e in log[18:])
    # episodes shipped: po4ao's episode 0 whole (its last row final with the integrator's first Obs),
    # then 16..23, 24..31, and 32..39 at stop (its last row missing); none from the integrator
    assert [(c.episode, c.first_frame, len(c.flags)) for c in chunks] == [(0, 0, 8), (1, 16, 8), (2, 24, 8), (3, 32, 8)]
    assert list(chunks[0].flags) == [m.FLAG_INTEGRATOR] * 8 and chunks[0].warmup
    assert list(chunks[1].flags) == [m.FLAG_INTEGRATOR] * 2 + [m.FLAG_POLICY] * 6
    assert list(chunks[3].flags) == [m.FLAG_POLICY] * 7 + [m.FLAG_MISSING]
    # every Obs is one row, counted by one runner: 18 integrator-law rows, 21 policy, the last missing
    rows = {f: sw.counters[f"rows_{f}"] for f in m.REPLAY_FLAGS}
    assert sum(rows.values()) == 40
    assert (rows["integrator"], rows["policy"], rows["missing"], rows["held"], rows["safe"]) == (18, 21, 1, 0, 0)
    assert sw.episode == 5 and sw.counters["controller_switches"] == 2


def test_switches_through_the_baselines_each_at_the_outgoing_runners_boundary():
    """integrator -> modal-gains -> predictive -> integrator: each at the outgoing runner's boundary,
    the rows still exact; a parked runner's finish adds no row."""
    cfg = _cfg()
    sw = _switching("integrator", cfg)
    dm = Dm(1)
    names = []
    plan = {2: "modal-gains", 9: "predictive", 17: "integrator"}
    for t in range(30):
        if t in plan:
            sw.handle(_req("controller", controller=plan[t]))
        _frame(sw, dm)
        names.append(sw.in_loop)
    sw.finish()
    assert names == ["integrator"] * 8 + ["modal-gains"] * 8 + ["predictive"] * 8 + ["integrator"] * 6
    assert all(isinstance(r, Runner) for r in sw.runners()) and len(sw.runners()) == 3
    assert sum(sw.counters[f"rows_{f}"] for f in m.REPLAY_FLAGS) == 30 and sw.counters["rows_missing"] == 1
    assert sw.episode == 3 and sw.take_finished() is None


def test_learning_only_controllers_and_bad_requests_are_refused_and_change_nothing():
    cfg = _cfg()
    sw = _switching("integrator", cfg)
    before = sw.state()
    bad = [(_req("gain", value=1.5), "value"), (_req("gain", value=-0.1), "value"), (_req("gain", value=float("nan")), "value"),
           (_req("leak", value=0.0), "value"), (_req("leak", value=1.2), "value"),
           (_req("controller", controller="pid"), "value"), (_req("controller", controller=""), "value"),
           (_req("explode"), "action"), (_req("warmup"), "action"), (_req("hold", on=True), "action"),
           (_req("controller", controller="po4ao"), "action")]
    for req, reason in bad:
        with pytest.raises(ControlRefused) as exc:
            sw.handle(req)
        assert exc.value.reason == reason, (req.action, exc.value.message)
    with pytest.raises(ControlRefused) as exc:
        sw.handle(_req("controller", controller="po4ao"))
    assert "restart it with --controller po4ao" in exc.value.message
    assert sw.state() == before and not sw._due
    dm = Dm(2)
    for _ in range(20):  # nothing was recorded: the law stays the config's
        obs, v, _, _ = _frame(sw, dm)
        np.testing.assert_array_equal(v, integrator_step(obs.applied_command.astype(float), obs.obs.astype(float), GAIN, LEAK))
    assert sw.switches == 0


# ---------------------------------------------------------------------------------------------
# Operator settings


@pytest.mark.parametrize("controller", ["integrator", "po4ao"])
def test_gain_and_leak_take_effect_at_the_boundary_and_not_before(controller):
    """The integrator: both; PO4AO's warm-up integrator (no noise here): the gain, its leak stays
    the config's (its model learned the loop with it)."""
    cfg = _cfg(warmup_episodes=5)
    sw = _switching(controller, cfg)
    dm = Dm(3)
    for t in range(24):
        if t == 3:
            assert sw.handle(_req("gain", value=0.2))[0] == "episode boundary"
            eff, msg = sw.handle(_req("leak", value=0.9))
            assert eff == "episode boundary" and "PO4AO keeps control.leak" in msg
        obs, v, _, _ = _frame(sw, dm)
        g, lk = (GAIN, LEAK) if t < T else (0.2, 0.9 if controller == "integrator" else LEAK)
        want = integrator_step(obs.applied_command.astype(float), obs.obs.astype(float), g, lk)
        np.testing.assert_allclose(v, want, rtol=1e-6, atol=1e-7)  # PO4AO: o_t as float32 in a_t
        if controller == "integrator":
            np.testing.assert_array_equal(v, want)
    s = sw.state()
    assert (s["gain"], s["leak"], s["pending"]) == (0.2, 0.9, False)


def test_settings_reach_a_parked_runner_and_one_built_later():
    """A gain set while PO4AO is parked is its warm-up integrator's when it is back; a runner built
    after the setting starts with it."""
    cfg = _cfg(warmup_episodes=5)
    sw = _switching("po4ao", cfg)
    dm = Dm(4)
    sw.handle(_req("controller", controller="integrator"))
    for t in range(26):
        if t == 9:
            sw.handle(_req("gain", value=0.25))
        if t == 17:
            sw.handle(_req("controller", controller="po4ao"))
        obs, v, who, _ = _frame(sw, dm)
        if t >= 16:  # the integrator's boundary at 16 put 0.25 in; PO4AO back from 24
            want = integrator_step(obs.applied_command.astype(float), obs.obs.astype(float), 0.25, LEAK)
            np.testing.assert_allclose(v, want, rtol=1e-6, atol=1e-7)
    assert sw.in_loop == "po4ao" and sw.runner("po4ao").integrator.gain == 0.25
    assert sw.runner("integrator").gain == 0.25 and sw.runner("integrator").leak == LEAK


def test_warmup_restarts_the_noise_schedule_from_sigma_max():
    cfg = _cfg(warmup_episodes=2, warmup_noise=0.05)
    sw = _switching("po4ao", cfg)
    po4ao = sw.runner("po4ao")
    sigma_max = po4ao.noise_sigma(0)
    assert sigma_max == pytest.approx(0.1) and po4ao.noise_sigma(1) == pytest.approx(0.05)
    dm = Dm(5)
    sigmas, phases, noisy, chunks = [], [], [], []
    for t in range(7 * T):
        if t == 4 * T + 3:  # episode 4 (policy phase, no weights: the plain integrator)
            eff, msg = sw.handle(_req("warmup"))
            assert eff == "episode boundary" and "2 episodes" in msg and sw.state()["warmup_requested"]
        obs, v, _, _ = _frame(sw, dm)
        if t % T == 0:
            sigmas.append(po4ao._sigma)
            phases.append(sw.phase)
        want = integrator_step(obs.applied_command.astype(float), obs.obs.astype(float), GAIN, LEAK)
        noisy.append(not np.allclose(v, want, rtol=1e-6, atol=1e-7))
        while (c := sw.take_finished()) is not None:
            chunks.append(c)
    assert phases == ["warmup", "warmup", "policy", "policy", "policy", "warmup", "warmup"]
    assert sigmas == pytest.approx([sigma_max, sigma_max / 2, 0, 0, 0, sigma_max, sigma_max / 2])
    per_episode = [any(noisy[e * T:(e + 1) * T]) for e in range(7)]
    assert per_episode == [True, True, False, False, False, True, True]
    assert [c.warmup for c in chunks] == [True, True, False, False, False, True]
    assert po4ao.counters["warmup_restarts"] == 1 and not sw.state()["warmup_requested"]


def test_hold_keeps_the_policy_version_until_released_then_the_newest_goes_in():
    cfg = _cfg()
    sw = _switching("po4ao", cfg)
    po4ao = sw.runner("po4ao")
    dm = Dm(6)
    versions = []
    for t in range(5 * T):
        if t == 2:
            sw.offer_policy(_policy(po4ao, 1), 1)  # in from the boundary at 8
        if t == 9:
            assert "hold on" in sw.handle(_req("hold", on=True))[1]
        if t == 10:
            assert sw.offer_policy(_policy(po4ao, 2), 2) and sw.offer_policy(_policy(po4ao, 3), 3)
        if t == 20:
            assert sw.state()["waiting_version"] == 3 and sw.policy_version == 1
            sw.handle(_req("hold", on=False))
        _frame(sw, dm)
        versions.append(sw.policy_version)
    # held at the boundaries of 16; released for the one at 24: version 3 (2 never ran)
    assert versions[8:24] == [1] * 16 and versions[24:] == [3] * 16
    assert sw.state()["hold"] is False and po4ao.waiting_version == 0


# ---------------------------------------------------------------------------------------------
# On the fake bus: the actor's control queryable


def _calibration() -> m.Calibration:
    rng = np.random.default_rng(3)
    return m.Calibration(loop=LOOP, mask=MASK, modal_basis=BASIS.astype(np.float32), n_controlled=N_CONTROLLED,
                         command_matrix=rng.standard_normal((N_ACT, 2 * N_ACT)).astype(np.float32), loop_hz=500.0,
                         delay_frames=2, config_toml=config_mod.to_toml(config_mod.load("tiny")))


def _until(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.001)  # the poll period of this deadline-bounded wait


def test_the_actor_service_obeys_a_trusted_console_at_its_boundary_and_refuses_others():
    from po4ao.actor.service import ActorService

    net = FakeNetwork()
    k = Keys(LOOP)
    plant = FakeBus(net, role="plant", cfg=BusConfig(loop=LOOP))
    payload = m.encode(_calibration())
    plant.queryable(k.calibration, lambda _p: payload)
    plant.liveliness_token(k.alive_token("plant", plant.zid))
    obs_pub, cmds = plant.publisher(k.obs, kind="latest"), plant.subscribe(k.cmd, kind="fifo")
    cfg = _cfg()
    frames = 40
    with FakeBus(net, role="actor", cfg=BusConfig(loop=LOOP)) as bus, \
            FakeBus(net, role="client", cfg=BusConfig(loop=LOOP)) as console_bus, \
            FakeBus(net, role="client", cfg=BusConfig(loop=LOOP)) as stranger_bus:
        svc = ActorService(cfg, bus, k, ActorOptions(controller="integrator", frames=frames))
        out: dict = {}
        thread = threading.Thread(target=lambda: out.setdefault("summary", svc.run()), daemon=True)
        thread.start()
        assert plant.wait_alive(k.alive_any("actor"), timeout_s=10)
        console = ControlClient(console_bus, k).start()
        stranger = ControlClient(stranger_bus, k)  # no console token
        dm = Dm(7)
        controllers = []
        for t in range(frames):
            if t == 3:
                r = stranger.request("actor", "controller", controller="modal-gains")
                assert r is not None and not r.accepted and r.reason == "untrusted"
                r = console.request("actor", "gain", value=2.0)
                assert not r.accepted and r.reason == "value" and "outside [0, 1]" in r.message
                r = console.request("actor", "controller", controller="modal-gains")
                assert r.accepted and r.effective == "episode boundary"
                assert (r.state["controller"], r.state["controller_requested"]) == ("integrator", "modal-gains")
                _until(lambda: svc.runner.runner("modal-gains") is not None)  # built off the loop thread
            obs = dm.obs()
            obs_pub.put(m.encode(m.Obs(loop=LOOP, session=plant.zid, seq=t, frame=obs.frame, obs=obs.obs, residual_nm=1.0,
                                       safe_mode=False, applied_command=obs.applied_command,
                                       applied_source=obs.applied_source, applied_frame=obs.applied_frame)))
            s = cmds.recv(timeout_s=10)
            assert s is not None
            c = m.decode(s.payload, m.Cmd, loop=LOOP, n_act=N_ACT)
            dm.take(c.command)
            controllers.append(svc.runner.in_loop)
            if t == 30:
                r = console.request("actor", "state")
                assert r.accepted and r.state["controller"] == "modal-gains" and r.state["switches"] == 1
                assert r.state["phase"] == "tuning" and r.state["episode"] == 3
        thread.join(10)
        console.close()
    st = out["summary"]
    assert controllers == ["integrator"] * 8 + ["modal-gains"] * (frames - 8)
    assert (st["control_requests"], st["control_accepted"], st["rejected_control"]) == (4, 2, 2)
    assert st["rejected_control_untrusted"] == 1 and st["rejected_control_value"] == 1
    assert st["controller_switches"] == 1 and sum(st[f"rows_{f}"] for f in m.REPLAY_FLAGS) == frames
    plant.close()
