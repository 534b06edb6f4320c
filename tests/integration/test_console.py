"""The operator console in a real browser (headless chromium through selenium) against real plant,
actor (PO4AO) and learner processes on `tiny`, and the real `po4ao console` process: the page
loads and follows the loop, and its controls reach the services (what the services then report in
their Status, read by the test on its own bus session, is the evidence)."""

from __future__ import annotations

import os
import shutil
import time
import urllib.request
from pathlib import Path

import pytest

from po4ao.common.transport import messages as m
from po4ao.common.transport.bus import free_port
from po4ao.common.transport.keys import Keys

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = pytest.mark.skipif((CHROMIUM is None or CHROMEDRIVER is None) and not os.environ.get("CI"),
                                reason="needs Debian's chromium and chromium-driver (scripts/test installs them; "
                                       "under CI their absence fails)")

EPISODE = 200
# tiny with short episodes and warm-up (test_actor_learner.py's), the status five times a second so
# that a change shows within a fraction of an episode (500 Hz: 100 frames per status)
LOOP_SETTINGS = ["--scenario", "tiny", "--set", f"po4ao.episode_frames={EPISODE}", "--set", "po4ao.warmup_episodes=3",
                 "--set", "po4ao.pretrain_cycles=2", "--set", "plant.status_period_s=0.2", "--set", "plant.paced=true"]


class Statuses:
    """The Status stream of one service, on the test's bus session."""

    def __init__(self, bus, keys: Keys, service: str, procs):
        self.keys, self.service, self.procs = keys, service, procs
        self.sub = bus.subscribe(keys.status(service), kind="fifo")
        self.last: m.Status | None = None

    def until(self, pred, timeout_s: float, what: str) -> m.Status:
        """The first Status received from now on for which `pred` holds (those queued before are
        dropped; AssertionError after `timeout_s` [s])."""
        self.sub.drain()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.sub.recv(timeout_s=0.5)
            if s is not None:
                self.last = m.decode(s.payload, m.Status, loop=self.keys.loop_name)
                if pred(self.last):
                    return self.last
            for p in self.procs:
                assert p.proc.poll() is None, f"{p.name} exited while waiting for: {what}\n{p.output()[-3000:]}"
        raise AssertionError(f"{self.service}: not within {timeout_s:.0f} s: {what}; last status {self.last}")

    def next(self, timeout_s: float = 10.0) -> m.Status:
        """The next Status received from now on."""
        return self.until(lambda st: True, timeout_s, "a status")

    def following(self, timeout_s: float = 10.0) -> m.Status:
        """The next Status in the stream (queued ones first): to follow it without a gap."""
        s = self.sub.recv(timeout_s=timeout_s)
        assert s is not None, f"{self.service}: no status within {timeout_s:.0f} s"
        self.last = m.decode(s.payload, m.Status, loop=self.keys.loop_name)
        return self.last


def _browser(tmp_path: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1500,1250",
              f"--user-data-dir={tmp_path / 'chromium'}"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log")), options=opts)


def _answers(url: str, console) -> bool:
    """True once the console serves `url` (its process must be alive)."""
    assert console.proc.poll() is None, console.output()[-3000:]
    try:
        with urllib.request.urlopen(url, timeout=1.0) as r:
            return r.status == 200
    except OSError:
        return False


@pytest.mark.slow
def test_console_page_follows_the_loop_and_its_controls_reach_the_services(services, client_bus, loop_name,
                                                                            plant_endpoint, tmp_path):
    from selenium.webdriver.support.ui import Select, WebDriverWait

    k = Keys(loop_name)
    bus = client_bus("client")  # the test's own session: no console token
    port = free_port()
    plant = services("plant", ["po4ao-plant", *LOOP_SETTINGS, "--loop", loop_name, "--listen", plant_endpoint,
                               "--wait-actor", "120", "--no-progress"])
    learner = services("learner", ["po4ao-learner", *LOOP_SETTINGS, "--loop", loop_name, "--connect", plant_endpoint,
                                   "--device", "cpu", "--threads", "1"])
    assert bus.wait_alive(k.alive("learner"), timeout_s=90), learner.output()[-3000:]
    actor = services("actor", ["po4ao-actor", *LOOP_SETTINGS, "--controller", "po4ao", "--loop", loop_name,
                               "--connect", plant_endpoint])
    console = services("console", ["po4ao", "console", "--loop", loop_name, "--connect", plant_endpoint,
                                   "--port", str(port)])
    procs = (plant, learner, actor, console)
    st = {s: Statuses(bus, k, s, procs) for s in ("plant", "actor", "learner")}
    url = f"http://127.0.0.1:{port}/"
    st["actor"].until(lambda s: s.counters.get("frames", 0) > 0, 90, "the actor in the loop")

    driver = _browser(tmp_path)
    try:
        wait = WebDriverWait(driver, 30, poll_frequency=0.2)
        wait.until(lambda d: _answers(url + "api/state", console))
        text = lambda i: driver.find_element("id", i).text  # noqa: E731
        click = lambda i: driver.find_element("id", i).click()  # noqa: E731

        def answer(service: str, action: str) -> str:
            """The page's answer line of `service` once it answers `action` (accepted or refused)."""
            wait.until(lambda d: text(f"answer-{service}").startswith(f"{action}: ") and "sent" not in text(f"answer-{service}"))
            return text(f"answer-{service}")

        # 1. the page loads, and its live residual changes over time
        driver.get(url)
        wait.until(lambda d: text("residual") not in ("", "-"))
        first = text("residual")
        float(first)
        wait.until(lambda d: text("residual") not in ("", "-", first))
        wait.until(lambda d: text("actor-frames") not in ("", "-") and text("controller-now") not in ("", "-"))

        # 2. an untrusted session (the test's bus, no console token): refused, counted, nothing changes
        req = m.ControlRequest(loop=loop_name, session=bus.zid, service="actor", action="controller", controller="integrator")
        replies = bus.get(k.control("actor"), timeout_s=5.0, payload=m.encode(req))
        assert len(replies) == 1
        r = m.decode(replies[0], m.ControlReply, loop=loop_name)
        assert not r.accepted and r.reason == "untrusted" and r.state["controller_requested"] == "po4ao", r
        st["actor"].until(lambda s: s.counters.get("rejected_control_untrusted", 0) >= 1, 10, "the refusal counted")

        # 3. safe mode on and off from the page shows in the plant's counters
        before = st["plant"].next()
        click("safe-on")
        assert answer("plant", "safe_mode").startswith("safe_mode: accepted"), text("answer-plant")
        on = st["plant"].until(lambda s: s.state == "safe_mode" and s.counters["safe_mode_frames"] >= before.counters["safe_mode_frames"] + 50,
                               20, "safe-mode frames growing")
        click("safe-off")
        wait.until(lambda d: "accepted" in text("answer-plant") and "safe mode off" in text("answer-plant"))
        off = st["plant"].until(lambda s: s.state != "safe_mode", 10, "safe mode left")
        later = st["plant"].until(lambda s: s.counters["frames"] >= off.counters["frames"] + 200, 20, "frames after safe mode")
        assert later.counters["safe_mode_frames"] == off.counters["safe_mode_frames"] >= on.counters["safe_mode_frames"]
        wait.until(lambda d: int(text("plant-safe-frames")) >= off.counters["safe_mode_frames"])

        # 4. pause / resume from the page shows in the learner's cycle count
        st["learner"].until(lambda s: s.counters.get("cycles", 0) >= 1, 90, "a first training cycle")
        click("pause")
        assert answer("learner", "pause").startswith("pause: accepted"), text("answer-learner")
        paused = st["learner"].until(lambda s: s.state == "paused", 60, "the learner paused")
        cycle_s = paused.counters.get("cycle_s", 1.0)
        span_ns = max(2.0, 3 * cycle_s) * 1e9  # three cycles' time (at least 2 s) of statuses
        while (s := st["learner"].following()).t_ns < paused.t_ns + span_ns:
            assert s.state == "paused" and s.counters["cycles"] == paused.counters["cycles"], s
        wait.until(lambda d: text("learner-paused") == "true")
        click("resume")
        assert answer("learner", "resume").startswith("resume: accepted"), text("answer-learner")
        st["learner"].until(lambda s: s.counters["cycles"] > paused.counters["cycles"], 60, "cycles going on")
        wait.until(lambda d: int(text("learner-cycles")) > paused.counters["cycles"])

        # 5. PO4AO -> integrator from the page: in the actor's status within one episode, frames going on
        pre = st["actor"].next()
        assert "po4ao in the loop" in pre.message, pre.message
        Select(driver.find_element("id", "controller-select")).select_by_value("integrator")
        click("controller-apply")
        said = answer("actor", "controller")
        assert said.startswith("controller: accepted") and "episode boundary" in said, said
        # the statuses since `pre`, in order: the first that shows the request recorded, then the switch
        # at the boundary that follows it (one episode later, two with the runner's build on a busy host)
        asked = st["actor"].following()
        while "controller integrator," not in asked.message:
            asked = st["actor"].following()
            assert asked.t_ns < pre.t_ns + 60e9, f"the request not in the actor's status within 60 s: {asked}"
        switched = asked
        while not (switched.state == "integrator" and "integrator in the loop" in switched.message):
            switched = st["actor"].following()
            assert switched.t_ns < asked.t_ns + 30e9, f"the integrator not in the loop within 30 s: {switched}"
        assert switched.counters["episodes"] <= asked.counters["episodes"] + 2, (asked.counters, switched.counters)
        going = st["actor"].until(lambda s: s.counters["frames"] > switched.counters["frames"] + EPISODE, 20, "frames going on")
        assert going.state == "integrator"
        wait.until(lambda d: text("controller-now") == "integrator")

        # the screenshot (docs/figures/console.png when PO4AO_SCREENSHOT_DIR is set)
        wait.until(lambda d: d.execute_script("return document.getElementById('img-psf').naturalWidth > 0"))
        assert driver.save_screenshot(str(tmp_path / "console.png"))
        if os.environ.get("PO4AO_SCREENSHOT_DIR"):
            out = Path(os.environ["PO4AO_SCREENSHOT_DIR"])
            out.mkdir(parents=True, exist_ok=True)
            shutil.copy(tmp_path / "console.png", out / "console.png")
        assert (tmp_path / "console.png").stat().st_size > 10_000
    finally:
        driver.quit()
    assert console.stop() == 0, console.output()[-3000:]
