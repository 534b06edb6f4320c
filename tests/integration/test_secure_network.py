"""The multi-machine configuration of docs/operations.md, run for real: a Zenoh router with TLS,
client certificates (mTLS) and access control keyed on the certificates' common names, opened by
zenoh-python from the very JSON5 block of the document (zenohd runs the same Rust code)."""

from __future__ import annotations

import re
import shutil
import subprocess
import time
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
        time.sleep(1.0)  # the subscriptions reach the router
        actor.publisher(k.cmd, kind="reliable").put(b"cmd from the actor host")
        viewer.publisher(k.cmd, kind="reliable").put(b"cmd from the viewer host")
        plant.publisher(k.obs, kind="reliable").put(b"obs from the plant host")
        viewer.publisher(k.obs, kind="reliable").put(b"obs from the viewer host")
        deadline = time.monotonic() + 3.0
        while (len(cmds) < 1 or len(obs_at_actor) < 1 or len(obs_at_viewer) < 1) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # anything the router would wrongly forward arrives meanwhile
        # the router drops what a host may not publish: commands from anyone but the actor's host,
        # observations from anyone but the plant's; the others still read
        assert [s.payload for s in cmds.drain()] == [b"cmd from the actor host"]
        assert [s.payload for s in obs_at_actor.drain()] == [b"obs from the plant host"]
        # (a session's own publication reaches its own subscriber locally, without the router)
        assert sorted(s.payload for s in obs_at_viewer.drain()) == [b"obs from the plant host", b"obs from the viewer host"]
