"""`po4ao-plant`'s command line: the plant service (`po4ao.plant.service.serve`) on the model its config
names (`po4ao.plant.backends.build_system`). Apart from the service so that the OOPAO backend, which
serves a user's own objects through the same body, and the model chooser, which builds the backend,
import each other in one direction only."""

from __future__ import annotations

from typing import Any

from po4ao.common.service.options import Invocation, ServiceCommand

from .backends import build_system
from .options import PlantOptions
from .service import DESCRIPTION, describe, serve


def _serve(inv: Invocation) -> dict[str, Any]:
    return serve(inv, build_system)


COMMAND = ServiceCommand("plant", DESCRIPTION, PlantOptions, _serve, describe)
main, build_parser = COMMAND.main, COMMAND.build_parser


__all__ = ["COMMAND", "build_parser", "main"]
