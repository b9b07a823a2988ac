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
#: from the shared evaluation starts (7,000,000 + i) and the run-seeded ones earlier final evaluations
#: used (seed + 1,000,000 + i).
SELECT_SEED = 8_000_000
#: File of a checkpoint that holds the selection.
SELECTION_FILE = "selection.pt"


class PolicySelection:
    """The best actor seen so far by its mean return on the selection starts.

    The evaluations every ``select_every`` steps (:meth:`consider`) are the run's own and go on
    through a resume; the last policy of a run segment (:meth:`consider_end`) is a candidate for
    that segment's result only, so that a run extended by a resume chooses as the longer run
    would.

    Attributes:
        step: the training step of the chosen actor (None before the first evaluation).
        score: its mean return (plant units, higher is better).
        history: ``(step, score)`` of every evaluation on the ``select_every`` grid.
    """

    def __init__(self) -> None:
        self.history: list[tuple[int, float]] = []
        self._best: tuple[int, float, dict[str, torch.Tensor]] | None = None
        self._end: tuple[int, float, dict[str, torch.Tensor]] | None = None
        self._last: dict[str, torch.Tensor] | None = None

    def consider(self, step: int, score: float, actor: torch.nn.Module) -> bool:
        """Record an evaluation; keep a copy of ``actor`` if it is the best so far. Returns whether it is."""
        self.history.append((int(step), float(score)))
        if not math.isfinite(score) or (self._best is not None and score <= self._best[1]):
            return False
        self._best = (int(step), float(score), copy.deepcopy(actor.state_dict()))
        return True

    def consider_end(self, step: int, score: float, actor: torch.nn.Module) -> None:
        """The segment's last policy as a candidate (not carried on by a resume)."""
        if math.isfinite(score):
            self._end = (int(step), float(score), copy.deepcopy(actor.state_dict()))

    def _chosen(self) -> tuple[int, float, dict[str, torch.Tensor]] | None:
        if self._end is not None and (self._best is None or self._end[1] > self._best[1]):
            return self._end
        return self._best

    @property
    def step(self) -> int | None:
        chosen = self._chosen()
        return None if chosen is None else chosen[0]

    @property
    def score(self) -> float:
        chosen = self._chosen()
        return -math.inf if chosen is None else chosen[1]

    @property
    def has_choice(self) -> bool:
        return self._chosen() is not None

    def held(self, actor: torch.nn.Module) -> dict[str, torch.Tensor]:
        """A copy of the weights the run's final policy would have if the run ended now without a
        last evaluation: the chosen ones, else ``actor``'s (no evaluation yet)."""
        chosen = self._chosen()
        return copy.deepcopy(chosen[2] if chosen is not None else actor.state_dict())

    def apply(self, actor: torch.nn.Module) -> dict[str, torch.Tensor]:
        """Load the chosen weights into ``actor``; returns the weights it had (the last ones)."""
        chosen = self._chosen()
        if chosen is None:
            raise RuntimeError("no policy has been selected yet")
        last = copy.deepcopy(actor.state_dict())
        actor.load_state_dict(chosen[2])
        return last

    def finish_run(self, actor: torch.nn.Module, record: Any, step: int) -> None:
        """At the end of a run: ``actor`` takes the chosen weights (if any), and the run's record says so."""
        if not self.has_choice:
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
        torch.save({"history": self.history, "best": self._best, "end": self._end}, path)

    @classmethod
    def load(cls, path: Path, *, resume: bool = True) -> PolicySelection:
        """The selection saved in ``path``; for a resume (default) without the segment's end candidate."""
        d = torch.load(path, weights_only=True)
        sel = cls()
        sel.history = [(int(s), float(v)) for s, v in d["history"]]
        for name in ("best",) if resume else ("best", "end"):
            if d[name] is not None:
                step, score, actor = d[name]
                setattr(sel, f"_{name}", (int(step), float(score), actor))
        return sel


def apply_checkpoint_selection(actor: torch.nn.Module, checkpoint: Path) -> dict[str, Any] | None:
    """Give ``actor`` the selected weights stored in ``checkpoint``, if it has a selection.

    Returns the selection's :meth:`PolicySelection.to_dict`, or None (no selection: the actor keeps
    the checkpoint's last weights).
    """
    path = Path(checkpoint) / SELECTION_FILE
    if not path.is_file():
        return None
    sel = PolicySelection.load(path, resume=False)
    if not sel.has_choice:
        return None
    sel.apply(actor)
    return sel.to_dict()


__all__ = ["SELECTION_FILE", "SELECT_SEED", "PolicySelection", "apply_checkpoint_selection"]
