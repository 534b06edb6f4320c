"""`po4ao-actor`'s options (the "run" group of its --help; the config holds the control law)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .inference import DEVICES, INFERENCE, PRECISIONS, choose

CONTROLLERS = ("po4ao", "integrator", "modal-gains", "predictive")
"""Values of --controller."""
SPIN_WAIT = ("auto", "on", "off")
"""Values of --spin-wait."""


@dataclass
class ActorOptions:
    """The controller in the loop, on one pinned core."""

    controller: str = field(default="po4ao", metadata={"choices": CONTROLLERS})
    """po4ao: warm-up, then the learned policy; integrator: the plain leaky integrator forever (control.gain, control.leak), no learning; modal-gains: the integrator with one gain per KL mode, tuned from the loop's telemetry ([modal_gains]); predictive: a least-squares predictor of the pseudo-open-loop modes, refitted from telemetry ([predictive])."""
    cpu: int | None = None
    """Pin the actor to this core (sched_setaffinity)."""
    realtime: bool = True
    """Ask for SCHED_FIFO for the loop thread (where permitted; --no-realtime: normal scheduling)."""
    spin_wait: str = field(default="auto", metadata={"choices": SPIN_WAIT})
    """Between frames, poll for the next Obs instead of sleeping in the kernel (keeps the core awake and its caches warm; burns that core): on, off; auto: on when pinned to one core with SCHED_FIFO (a core of its own)."""
    frames: int | None = None
    """Stop after answering this many observations (default: run until stopped) [frames]."""
    wait_plant: float = 60.0
    """Longest wait for the plant's calibration [s]."""
    wait_learner: float = 0.0
    """po4ao: longest wait for a live learner before answering the plant, so that it gets the warm-up episodes (0: a late learner is not an error) [s]."""
    inference: str = field(default="auto", metadata={"choices": INFERENCE})
    """po4ao: the policy's inference path: compiled (C++ kernel, two calls per frame), python (torch ops), reference (Policy.forward); auto: compiled where built, else python."""
    precision: str = field(default="auto", metadata={"choices": PRECISIONS})
    """po4ao: bf16 for layer 2 and the history part (compiled path; only where the CPU has amx_bf16 or avx512_bf16); auto: bf16 where native, else fp32."""
    device: str = field(default="cpu", metadata={"choices": DEVICES})
    """po4ao: where inference runs (cuda: captured CUDA graphs, fp32, where torch sees a GPU; else the CPU path, and the log says why)."""
    summary_json: Path | None = None
    """Write the run's counters and latencies as JSON to this file."""

    def check(self) -> None:
        """Raise ValueError for values the actor cannot run with."""
        if self.frames is not None and self.frames < 1:
            raise ValueError("--frames must be >= 1")
        if self.spin_wait not in SPIN_WAIT:
            raise ValueError(f"--spin-wait must be one of {SPIN_WAIT}")
        if self.wait_plant < 0 or self.wait_learner < 0:
            raise ValueError("--wait-plant and --wait-learner must be >= 0")
        if self.controller == "po4ao":
            choose(self.inference, self.precision, self.device)  # bf16 on a CPU without it: a ValueError
