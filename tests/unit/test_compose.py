"""The deployment files: the compose file parses as a Compose file, and every service runs a command
that exists (a console script of this package, or of rerun-sdk for the viewer)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import yaml

COMPOSE = Path(__file__).resolve().parents[2] / "compose" / "docker-compose.yml"


def _docker_compose() -> str:
    exe = shutil.which("docker-compose")
    assert exe, "docker-compose is not installed (scripts/test installs Debian's docker-compose when absent)"
    return exe


def test_compose_file_parses_as_a_compose_file():
    for extra in ([], ["--profile", "gpu"]):
        out = subprocess.run([_docker_compose(), "-f", str(COMPOSE), *extra, "config"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        resolved = yaml.safe_load(out.stdout)
        assert {"router", "plant", "actor", "learner", "learner-gpu", "viewer"} <= set(resolved["services"])
        assert resolved["services"]["actor"]["cpuset"] == "0"
        gpu = resolved["services"]["learner-gpu"]["deploy"]["resources"]["reservations"]["devices"][0]
        assert gpu["capabilities"] == ["gpu"]


def test_every_service_command_exists():
    scripts = {ep.name for ep in metadata.entry_points(group="console_scripts")}
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    for name, svc in services.items():
        if name == "router":
            assert svc["image"].startswith("eclipse/zenoh:")
            continue
        command = svc["command"][0]
        assert command in scripts, f"service {name}: {command!r} is not a console script here"
        if command.startswith("po4ao-"):
            args = [re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", a) for a in svc["command"][1:]]  # the defaults
            out = subprocess.run([str(Path(sys.executable).parent / command), *args, "--print-config"],
                                 capture_output=True, text=True, timeout=120)
            assert out.returncode == 0, (name, out.stderr)  # every flag and the scenario are accepted
