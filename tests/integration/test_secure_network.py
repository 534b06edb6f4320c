"""The multi-machine configuration of docs/operations.md, run for real: a Zenoh router with TLS,
client certificates (mTLS) and access control keyed on the certificates' common names, opened by
zenoh-python from the very JSON5 block of the document (zenohd runs the same Rust code)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from po4ao.common.transport.bus import Bus, free_port
from po4ao.common.config import BusConfig
from po4ao.common.transport.keys import Keys

DOC = Path(__file__).resolve().parents[2] / "docs" / "operations.md"
HOSTS = ("actor.papyrus.ohp", "rtc.papyrus.ohp", "learner.papyrus.ohp", "viewer.papyrus.ohp")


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


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_the_documented_router_config_lets_only_the_actor_host_command_the_dm(tmp_path):
    _certificates(tmp_path)
    port = free_port()
    block = re.search(r"```json5\n(.*?)```", DOC.read_text(), re.S)
    assert block, "docs/operations.md lost its router configuration"
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(block.group(1).replace("/certs/", f"{tmp_path}/").replace("tls/0.0.0.0:7447", f"tls/localhost:{port}"))

    def client(host: str) -> Bus:
        cfg = tmp_path / f"{host}.json5"
        cfg.write_text('{ mode: "client", connect: { endpoints: ["tls/localhost:%d"] }, transport: { link: { tls: {'
                       ' root_ca_certificate: "%s/ca.crt", connect_private_key: "%s/%s.key", connect_certificate: "%s/%s.crt",'
                       ' enable_mtls: true } } } }' % (port, tmp_path, tmp_path, host, tmp_path, host))
        return Bus(BusConfig(loop="papyrus", mode="client", zenoh_config=str(cfg)), role="client")

    k = Keys("papyrus")
    with Bus(BusConfig(loop="papyrus", mode="router", zenoh_config=str(router_cfg)), role="client"), \
            client("rtc.papyrus.ohp") as plant, client("actor.papyrus.ohp") as actor, client("viewer.papyrus.ohp") as viewer:
        cmds = plant.subscribe(k.cmd, kind="fifo")
        obs_at_actor = actor.subscribe(k.obs, kind="fifo")
        obs_at_viewer = viewer.subscribe(k.obs, kind="fifo")
        # Routes before the puts. Each reader declares a token after its subscription: a session
        # that sees the token knows the router had the subscription first (a session's declarations
        # arrive in order). The plant must reach both obs readers, the viewer the actor's.
        actor.liveliness_token("po4ao/papyrus/alive/test/actor")
        viewer.liveliness_token("po4ao/papyrus/alive/test/viewer")
        for session, reader in ((plant, "actor"), (plant, "viewer"), (viewer, "actor")):
            assert session.wait_alive(f"po4ao/papyrus/alive/test/{reader}", timeout_s=10)
        pubs = {"actor cmd": actor.publisher(k.cmd, kind="reliable"), "viewer cmd": viewer.publisher(k.cmd, kind="reliable"),
                "plant obs": plant.publisher(k.obs, kind="reliable"), "viewer obs": viewer.publisher(k.obs, kind="reliable")}
        for name, pub in pubs.items():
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
