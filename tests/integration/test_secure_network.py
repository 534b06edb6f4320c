"""The multi-machine configuration of docs/operations.md, run for real: a Zenoh router with TLS,
client certificates (mTLS) and access control keyed on the certificates' common names, opened by
zenoh-python from the very JSON5 block of the document (zenohd runs the same Rust code)."""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from po4ao.common.config import BusConfig
from po4ao.common.transport.bus import Bus, free_port
from po4ao.common.transport.control_link import ControlClient, ControlServer
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import ControlReply, ControlRequest, decode, encode

DOC = Path(__file__).resolve().parents[2] / "docs" / "operations.md"
HOSTS = ("actor.papyrus.ohp", "rtc.papyrus.ohp", "learner.papyrus.ohp", "viewer.papyrus.ohp", "console.papyrus.ohp")


def _certificates(d: Path) -> None:
    """A CA, the router's certificate (for localhost) and one client certificate per host name."""
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.crt", "-days", "2", "-subj", "/CN=po4ao-test-ca")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\n")
    for name in ("router", *HOSTS):
        cn = "localhost" if name == "router" else name
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.crt", "-days", "2", "-extfile", "san.ext")


def _until(cond: Callable[[], object], timeout_s: float = 10.0) -> object:
    """`cond()`'s first truthy value, polled until `timeout_s` [s] (None if it never comes)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if out := cond():
            return out
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.02)  # polling a condition with a deadline, not waiting for a state blindly


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_the_documented_router_config_lets_each_host_do_only_its_own_job(tmp_path):
    _certificates(tmp_path)
    port = free_port()
    block = re.search(r"```json5\n(.*?)```", DOC.read_text(), re.S)
    assert block, "docs/operations.md lost its router configuration"
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(block.group(1).replace("/certs/", f"{tmp_path}/").replace("tls/0.0.0.0:7447", f"tls/localhost:{port}"))

    def client(host: str) -> Bus:
        cfg = tmp_path / f"{host}.json5"
        cfg.write_text('{ mode: "client", connect: { endpoints: ["tls/localhost:%d"] }, transport: { link: { tls: {'  # noqa: UP031 - JSON5's braces
                       ' root_ca_certificate: "%s/ca.crt", connect_private_key: "%s/%s.key", connect_certificate: "%s/%s.crt",'
                       ' enable_mtls: true } } } }' % (port, tmp_path, tmp_path, host, tmp_path, host))
        return Bus(BusConfig(loop="papyrus", mode="client", zenoh_config=str(cfg)), role="client")

    k = Keys("papyrus")
    with Bus(BusConfig(loop="papyrus", mode="router", zenoh_config=str(router_cfg)), role="client"), \
            client("rtc.papyrus.ohp") as plant, client("actor.papyrus.ohp") as actor, \
            client("viewer.papyrus.ohp") as viewer, client("console.papyrus.ohp") as console, \
            client("learner.papyrus.ohp") as learner:
        # the plant host: a real ControlServer (the handler only records) and the calibration
        handled: list[ControlRequest] = []
        server = ControlServer(plant, k, "plant", lambda req: (handled.append(req), "next frame")[1],
                               lambda: {"safe_mode": any(r.on for r in handled), "frames": 0}).start()
        plant.queryable(k.calibration, lambda _payload: b"calibration from the plant host")
        cmds = plant.subscribe(k.cmd, kind="fifo")
        # the viewer host declares a console token, the learner host queryables on the plant's keys:
        # neither may (a host's own queryables would answer its own queries locally, hence two hosts)
        viewer_console = ControlClient(viewer, k).start()
        impostor_calls: list[bytes | None] = []
        learner.queryable(k.calibration, lambda _payload: b"calibration from the learner host")
        learner.queryable(k.control("plant"), lambda payload: impostor_calls.append(payload))
        obs_at_actor = actor.subscribe(k.obs, kind="fifo")
        obs_at_viewer = viewer.subscribe(k.obs, kind="fifo")
        # Routes before the puts. A host's declarations reach the router and go on from it in order, so
        # once a later "marker" subscription of a host is matched elsewhere, its earlier declarations
        # (allowed or dropped) have been through the router. The markers are keys nobody else
        # subscribes to (a viewer may declare no token, so markers are subscriptions).
        actor.subscribe(k.status("plant"), kind="fifo")
        viewer.subscribe(k.science, kind="fifo")
        learner.subscribe(k.status("actor"), kind="fifo")
        markers = {"actor's marker at the plant": plant.publisher(k.status("plant"), kind="reliable"),
                   "actor's marker at the viewer": viewer.publisher(k.status("plant"), kind="reliable"),
                   "viewer's marker at the plant": plant.publisher(k.science, kind="reliable"),
                   "learner's marker at the plant": plant.publisher(k.status("actor"), kind="reliable")}
        pubs = {"actor cmd": actor.publisher(k.cmd, kind="reliable"), "viewer cmd": viewer.publisher(k.cmd, kind="reliable"),
                "plant obs": plant.publisher(k.obs, kind="reliable"), "viewer obs": viewer.publisher(k.obs, kind="reliable")}
        for name, pub in {**markers, **pubs}.items():
            assert pub.wait_matched(timeout_s=10), name
        pubs["actor cmd"].put(b"cmd from the actor host")
        pubs["viewer cmd"].put(b"cmd from the viewer host")
        pubs["plant obs"].put(b"obs from the plant host")
        pubs["viewer obs"].put(b"obs from the viewer host")

        def received(sub, n: int) -> list[bytes]:
            """The first `n` samples, then any more within 0.5 s (what the router would wrongly forward)."""
            got = [sub.recv(timeout_s=10) for _ in range(n)]
            while (extra := sub.recv(timeout_s=0.5)) is not None:
                got.append(extra)
            return [s.payload if s is not None else None for s in got]

        # the router drops what a host may not publish: commands from anyone but the actor's host,
        # observations from anyone but the plant's; the others still read
        assert received(cmds, 1) == [b"cmd from the actor host"]
        assert received(obs_at_actor, 1) == [b"obs from the plant host"]
        # (a session's own publication reaches its own subscriber locally, without the router)
        assert sorted(received(obs_at_viewer, 2)) == [b"obs from the plant host", b"obs from the viewer host"]

        # queries of the loop's state go through, answered by the plant's host only (the learner's
        # queryable on the same key was dropped: its marker shows the router had it first)
        for host in (actor, viewer):
            assert _until(lambda h=host: h.get(k.calibration, timeout_s=2)) == [b"calibration from the plant host"]

        # the console's host controls the plant: its token is trusted, its request obeyed
        operator = ControlClient(console, k).start()
        assert _until(lambda: console.zid in server.trusted), "the plant never saw the console's token"
        reply = operator.request("plant", "safe_mode", on=True, timeout_s=5)
        assert reply is not None and reply.accepted, reply
        assert (reply.reason, reply.effective, reply.state["safe_mode"]) == ("", "next frame", True)
        assert [(r.session, r.action, r.on) for r in handled] == [(console.zid, "safe_mode", True)]

        # the viewer's host does not: its token never reached the plant, and its requests never reach
        # the plant's server, not with its own session, not naming the console's, not through wildcards
        # (the viewer knows the routes: it got the calibration above, declared after the control queryable)
        assert server.trusted == {console.zid}
        assert viewer_console.request("plant", "safe_mode", on=False, timeout_s=1) is None
        spoofed = encode(ControlRequest(loop="papyrus", session=console.zid, seq=7, service="plant", action="safe_mode", on=False))
        for key in (k.control("plant"), "po4ao/papyrus/**", "po4ao/papyrus/plant/*", "po4ao/papyrus/*/control"):
            assert viewer.get(key, payload=spoofed, timeout_s=1) == [], key
        assert [r.session for r in handled] == [console.zid]
        counters = server.status()
        assert (counters["control_requests"], counters["control_accepted"], counters["rejected_control"]) == (1, 1, 0)

        # the console's requests reached only the plant's server: the learner's queryable on plant/control was dropped
        assert [decode(raw, ControlReply, loop="papyrus").session for raw in console.get(k.control("plant"), timeout_s=2,
                payload=encode(ControlRequest(loop="papyrus", session=console.zid, seq=8, service="plant", action="state")))] \
            == [plant.zid]
        assert impostor_calls == []
