"""`po4ao-learner`'s options (the "run" group of its --help; the config holds the algorithm)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

DEVICES = ("auto", "cpu", "cuda")
"""Values of --device."""


@dataclass
class LearnerOptions:
    """Trains the dynamics ensemble and the policy beside the loop."""

    device: str = field(default="auto", metadata={"choices": DEVICES})
    """Where to train: auto = cuda if torch sees a GPU, else cpu."""
    cpu: int | None = None
    """Pin the learner to this core (sched_setaffinity); on the CPU it then trains with one thread."""
    threads: int | None = None
    """torch threads on the CPU (default: 1 when pinned, torch's default otherwise)."""
    checkpoint: Path | None = None
    """Resume from this file if it exists; save there every --checkpoint-every seconds and at exit (a local file of ours only: it is unpickled when loaded)."""
    checkpoint_every: float = 30.0
    """Time between checkpoints (0: after every cycle) [s]."""
    max_versions: int | None = None
    """Stop after publishing this many policy versions in this run."""
    wait_plant: float = 60.0
    """Longest wait for the plant's calibration [s]."""
    summary_json: Path | None = None
    """Write the run's counters and learning history as JSON to this file."""

    def check(self) -> None:
        """Raise ValueError for values the learner cannot run with."""
        if self.max_versions is not None and self.max_versions < 1:
            raise ValueError("--max-versions must be >= 1")
        if self.threads is not None and self.threads < 1:
            raise ValueError("--threads must be >= 1")
        if self.checkpoint_every < 0 or self.wait_plant < 0:
            raise ValueError("--checkpoint-every and --wait-plant must be >= 0")
