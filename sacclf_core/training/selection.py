"""Policy selection: the run's final policy is the best one it evaluated, on start states of its own.

SAC's deterministic policy does not improve monotonically: on both systems it is measured to
drift late in a run, so the last minibatches decide the final policy more than the run does
(``benchmarks/results/learning.md``). With ``learn.select_every > 0`` the runner evaluates the
deterministic policy every ``select_every`` steps, as the run is configured (through the filter
for SAC-CLF), on ``learn.select_episodes`` start states that nothing else uses
(``reset(seed=SELECT_SEED + i)``, apart from the shared evaluation starts), and keeps a copy of
the actor with the highest mean return. When the run ends, the model's actor is that copy.

Selection only reads the run: training, its random streams and its checkpoints are those of the
same run without it (a checkpoint holds the last weights, for an exact continuation, and the
selection beside them in ``selection.pt``).
"""

from __future__ import annotations

import copy
import logging
import math
from pathlib import Path
from typing import Any

import torch

log = logging.getLogger(__name__)

#: Seed of the selection's start states (episode i from ``reset(seed=SELECT_SEED + i)``); apart
#: from the shared evaluation starts (7,000,000 + i) and the run-seeded ones (seed + 1,000,000 + i).
SELECT_SEED = 8_000_000
#: File of a checkpoint that holds the selection.
SELECTION_FILE = "selection.pt"


class PolicySelection:
    """The best actor seen so far by its mean return on the selection starts.

    Attributes:
        step: the training step of the kept actor (None before the first evaluation).
        score: its mean return (plant units, higher is better).
        history: ``(step, score)`` of every evaluation.
    """

    def __init__(self) -> None:
        self.step: int | None = None
        self.score = -math.inf
        self.history: list[tuple[int, float]] = []
        self._actor: dict[str, torch.Tensor] | None = None
        self._last: dict[str, torch.Tensor] | None = None

    def consider(self, step: int, score: float, actor: torch.nn.Module) -> bool:
        """Record an evaluation; keep a copy of ``actor`` if it is the best so far. Returns whether it is."""
        self.history.append((int(step), float(score)))
        if not math.isfinite(score) or score <= self.score:
            return False
        self.step, self.score = int(step), float(score)
        self._actor = copy.deepcopy(actor.state_dict())
        return True

    @property
    def has_choice(self) -> bool:
        return self._actor is not None

    def apply(self, actor: torch.nn.Module) -> dict[str, torch.Tensor]:
        """Load the kept weights into ``actor``; returns the weights it had (the last ones)."""
        if self._actor is None:
            raise RuntimeError("no policy has been selected yet")
        last = copy.deepcopy(actor.state_dict())
        actor.load_state_dict(self._actor)
        return last

    def finish_run(self, actor: torch.nn.Module, record: Any, step: int) -> None:
        """At the end of a run: ``actor`` takes the kept weights (if any), and the run's record says so."""
        if self._actor is None:
            return
        self._last = self.apply(actor)
        record.event("final_policy", step, selected_step=self.step, score=self.score, evaluations=len(self.history))
        log.info("final policy: the one of step %s (mean return %.4g on the selection starts)", self.step, self.score)

    def restore_last(self, actor: torch.nn.Module) -> None:
        """Undo :meth:`finish_run`: ``actor`` gets back the weights of the run's last step."""
        if self._last is not None:
            actor.load_state_dict(self._last)
            self._last = None

    def to_dict(self) -> dict[str, Any]:
        """What the run's summary and events report (no weights)."""
        return {"step": self.step, "score": None if self.step is None else self.score,
                "evaluations": len(self.history)}

    def save(self, path: Path) -> None:
        torch.save({"step": self.step, "score": self.score, "history": self.history, "actor": self._actor}, path)

    @classmethod
    def load(cls, path: Path) -> PolicySelection:
        d = torch.load(path, weights_only=True)
        sel = cls()
        sel.step = None if d["step"] is None else int(d["step"])
        sel.score = float(d["score"])
        sel.history = [(int(s), float(v)) for s, v in d["history"]]
        sel._actor = d["actor"]
        return sel


def apply_checkpoint_selection(actor: torch.nn.Module, checkpoint: Path) -> dict[str, Any] | None:
    """Give ``actor`` the selected weights stored in ``checkpoint``, if it has a selection.

    Returns the selection's :meth:`PolicySelection.to_dict`, or None (no selection: the actor keeps
    the checkpoint's last weights).
    """
    path = Path(checkpoint) / SELECTION_FILE
    if not path.is_file():
        return None
    sel = PolicySelection.load(path)
    if not sel.has_choice:
        return None
    sel.apply(actor)
    return sel.to_dict()


__all__ = ["SELECTION_FILE", "SELECT_SEED", "PolicySelection", "apply_checkpoint_selection"]
