"""Shared pytest fixtures."""

from __future__ import annotations

import functools

import pytest

from po4ao.common import config
from po4ao.plant.sim.system import AOSystem


@functools.cache
def _system(scenario: str, overrides: tuple[str, ...]) -> AOSystem:
    return AOSystem(config.load(scenario, list(overrides)))


@pytest.fixture
def make_system():
    """Build (and cache across tests: calibration takes seconds) an AOSystem for a scenario + overrides.

    Tests must `reset(seed)` it before use; they must not change its config.
    """

    def make(scenario: str, *overrides: str) -> AOSystem:
        return _system(scenario, tuple(overrides))

    return make
