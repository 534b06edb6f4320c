"""`po4ao-learner`'s options (the "run" group of its --help; the config holds the algorithm)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from po4ao.common.service.affinity import AffinityError, parse_cpus
from po4ao.learner.precision import PRECISIONS

DEVICES = ("auto", "cpu", "cuda")
"""Values of --device."""


@dataclass
class LearnerOptions:
    """Trains the dynamics ensemble and the policy beside the loop."""

    device: str = field(default="auto", metadata={"choices": DEVICES})
    """Where to train: auto = cuda if torch sees a GPU, else cpu."""
    cpu: str | None = field(default=None, metadata={"metavar": "CORES"})
    """Pin the learner to these cores (sched_setaffinity): one (1) or a set (0-3, 0,2,5); on the CPU it then trains with one torch thread per core."""
    threads: int | None = None
    """torch threads on the CPU (default: the --cpu set's size when pinned, torch's default otherwise)."""
    precision: str = field(default="auto", metadata={"choices": PRECISIONS})
    """Training arithmetic: bf16 autocast or fp32; auto = bf16 where the CPU (amx_bf16 / avx512_bf16) or the GPU runs it natively, else fp32 (weights, optimiser and losses stay fp32)."""
    checkpoint: Path | None = None
    """Resume from this file if it exists; save there every --checkpoint-every seconds and at exit, the replay's episodes in FILE.episodes/ beside it (a local file of ours only: it is unpickled when loaded)."""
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
        try:
            parse_cpus(self.cpu)
        except AffinityError as exc:
            raise ValueError(str(exc)) from None
        if self.checkpoint_every < 0 or self.wait_plant < 0:
            raise ValueError("--checkpoint-every and --wait-plant must be >= 0")
