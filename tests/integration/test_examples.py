"""The outside-client examples against the real plant: examples/minimal_actor.py closes the loop as
the plant's own integrator does, and examples/minimal_observer.py sees the plant's status and
science frames. Both use only zenoh, msgpack and numpy, as a client in another language would."""

from __future__ import annotations

import ast
import json
import re
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
FRAMES = 3000
ALLOWED_IMPORTS = {"zenoh", "msgpack", "numpy"}
DOC = (ROOT / "docs" / "protocol.md").read_text()


def _doc_client_config(endpoint: str) -> str:
    """docs/protocol.md's client config, on `endpoint`."""
    (block,) = re.findall(r"```json5\n(.*?)```", DOC, flags=re.S)
    assert "tcp/127.0.0.1:7448" in block
    return block.replace("tcp/127.0.0.1:7448", endpoint)


def _doc_summary_keys() -> dict[str, str]:
    """docs/protocol.md's summary keys -> 'both' or 'bus'."""
    rows = re.findall(r"^\| `(\w+)` \| (both|bus) \|", DOC, flags=re.M)
    assert rows
    return dict(rows)


def _wait_output(child, text: str, count: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while child.output().count(text) < count:
        assert child.poll() is None, child.output()[-3000:]
        assert time.monotonic() < deadline, f"{child.name}: fewer than {count} {text!r} within {timeout_s} s:\n{child.output()[-3000:]}"
        time.sleep(0.05)  # the poll period of this deadline-bounded wait


@pytest.mark.parametrize("name", ["minimal_actor.py", "minimal_observer.py"])
def test_examples_import_only_zenoh_msgpack_numpy_and_the_standard_library(name):
    tree = ast.parse((EXAMPLES / name).read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    outside = {m for m in imported if m not in sys.stdlib_module_names and m != "__future__"}
    assert outside <= ALLOWED_IMPORTS, outside
    # no unstable zenoh-python API (zenoh 1.x marks SourceInfo, entity ids, timestamps stacks, ... unstable)
    assert not {"source_info", "SourceInfo", "EntityGlobalId", "replier_id"} & {
        n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}


def test_minimal_actor_reproduces_the_plants_integrator_and_the_observer_sees_the_plant(services, loop_name, plant_endpoint, tmp_path):
    """Lockstep plant driven by the example actor against `po4ao-plant --standalone` on the same
    scenario, seed and frames: the same law on the same observations, so the same residual up to
    float32 rounding on the wire. Measured: 5e-9 relative on residual_nm_rms; allowed: 2e-5. A real
    difference is far above it: gain 0.401 instead of 0.4 gives 8e-4, one frame more delay 4e-2."""
    common = ["--scenario", "tiny", "--frames", str(FRAMES), "--no-progress"]
    alone = services("standalone", ["po4ao-plant", *common, "--standalone", "--summary-json", str(tmp_path / "alone.json")])
    plant = services("plant", ["po4ao-plant", *common, "--loop", loop_name, "--listen", plant_endpoint, "--wait-actor", "60",
                               "--summary-json", str(tmp_path / "bus.json")])
    observer = services("observer", ["python", str(EXAMPLES / "minimal_observer.py"), "--loop", loop_name,
                                   "--connect", plant_endpoint, "--count", "2"])
    # the lockstep plant publishes its status while it waits for an actor: the observer sees it
    _wait_output(observer, "status plant", 2, 60)
    client_cfg = tmp_path / "client.json5"  # the actor joins as a Zenoh client, on the doc's config
    client_cfg.write_text(_doc_client_config(plant_endpoint))
    actor = services("actor", ["python", str(EXAMPLES / "minimal_actor.py"), "--loop", loop_name,
                                "--zenoh-config", str(client_cfg), "--frames", str(FRAMES)])
    assert plant.wait(60) == 0, plant.output()[-3000:]
    assert actor.wait(30) == 0, actor.output()[-3000:]
    assert alone.wait(60) == 0, alone.output()[-3000:]
    assert observer.wait(30) == 0, observer.output()[-3000:]  # it exits once it has printed 2 science frames too

    assert f"answered {FRAMES} frames, refused 0 messages" in actor.output()
    assert "calibration: 69 actuators, 500 Hz, gain 0.4, leak 0.99" in actor.output()
    bus = json.loads((tmp_path / "bus.json").read_text())
    internal = json.loads((tmp_path / "alone.json").read_text())
    # every frame on the example's command, none refused, none on the plant's own integrator
    assert bus["frames"] == bus["cmd_frames"] == internal["frames"] == FRAMES
    assert bus["safe_mode_frames"] == 0 and bus["rejected_cmds"] == 0 and bus["stale_cmds"] == 0
    assert (bus["seed"], bus["gain"], bus["leak"]) == (internal["seed"], internal["gain"], internal["leak"])
    for key in ("residual_nm_rms", "strehl_1450"):
        rel = abs(bus[key] - internal[key]) / abs(internal[key])
        assert rel < 2e-5, (key, bus[key], internal[key], rel)
    assert bus["residual_nm_rms"] < 0.3 * bus["open_loop_nm_rms"]  # the loop is closed at all
    # the summary's keys are the ones docs/protocol.md lists
    documented = _doc_summary_keys()
    assert set(internal) == {k for k, where in documented.items() if where == "both"}
    assert {k for k in bus if not k.startswith("rejected_") or k == "rejected_cmds"} == set(documented)
    science = [ln for ln in observer.output().splitlines() if ln.startswith("science frame")]
    assert len(science) >= 2 and "Strehl 0." in science[-1]
