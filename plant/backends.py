"""The plant model a config names (`plant.backend`): the native `AOSystem` or the OOPAO backend."""

from __future__ import annotations

from po4ao.common.config import Config

from .model import PlantModel
from .sim.system import AOSystem


def build_system(cfg: Config) -> PlantModel:
    """`AOSystem` ('native') or `OOPAOSystem` ('oopao', imported only then: an optional dependency)."""
    if cfg.plant.backend == "oopao":
        from .oopao import OOPAOSystem

        return OOPAOSystem.from_config(cfg)
    return AOSystem(cfg)


__all__ = ["build_system"]
