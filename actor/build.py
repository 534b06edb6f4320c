"""The actor's runners, built in one place: the one for each `--controller`.

The concrete runners import the `Runner` contract (`po4ao.actor.runner`), never this module, so the
contract and its implementations import each other in one direction only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from po4ao.common import config as config_mod

from .options import CONTROLLERS
from .runner import IntegratorRunner, Runner


def make_runner(controller: str, cfg: config_mod.Config, mask: np.ndarray, modal_basis: np.ndarray,
                n_controlled: int, path: Any = None) -> Runner:
    """The runner for `--controller` (path: po4ao's inference path, po4ao.actor.inference.choose())."""
    if controller == "integrator":
        return IntegratorRunner(cfg, int(np.count_nonzero(mask)))
    if controller == "po4ao":
        from .episodes import EpisodeRunner  # torch: only for the learned controller

        return EpisodeRunner(cfg, mask, modal_basis, n_controlled, path=path)
    if controller == "modal-gains":
        from .modal_gains import ModalGainsRunner

        return ModalGainsRunner(cfg, mask, modal_basis, n_controlled)
    if controller == "predictive":
        from .predictive import PredictiveRunner

        return PredictiveRunner(cfg, mask, modal_basis, n_controlled)
    raise ValueError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")


__all__ = ["make_runner"]
