"""What a run reports: :class:`RunStatus` while it goes, :class:`RunSummary` when it ends."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sacclf_core.config import FilterParams


@dataclass(frozen=True)
class RunStatus:
    """A snapshot of a run, safe to read from any thread.

    Attributes:
        state: one of ``"created"``, ``"running"``, ``"paused"``, ``"stopping"``, ``"finished"``,
            ``"failed"``.
        step: environment steps done (over all resumed segments).
        total_steps: steps the run is configured for.
        episodes: training episodes finished.
        steps_per_s: recent training speed, env steps per second (0 when not running).
        last_cost: cost J of the last finished episode (NaN before the first).
        violation_rate: fraction of training steps so far whose measured V broke the decay rate.
        params: the filter parameters the next step uses.
        error: message of the failure when ``state == "failed"``.
        out_dir: the run directory.
        slack_rate: fraction of training steps so far that needed CLF slack.
        elapsed: wall time of this segment, s.
        use_filter: SAC-CLF (True) or plain SAC (False).
        filter_model: what the filter predicts with (``CLFQPFilter.model_in_use``): ``"learned"``,
            ``"bound"``, ``"nominal"``, or ``"nominal-only"`` while the learned model has no data yet.
    """

    state: str
    step: int
    total_steps: int
    episodes: int
    steps_per_s: float
    last_cost: float
    violation_rate: float
    params: FilterParams
    error: str | None
    out_dir: Path
    slack_rate: float = 0.0
    elapsed: float = 0.0
    use_filter: bool = True
    filter_model: str = "nominal"

    @property
    def eta_s(self) -> float:
        """Estimated seconds left (inf when the speed is unknown)."""
        left = max(self.total_steps - self.step, 0)
        return left / self.steps_per_s if self.steps_per_s > 0 else (0.0 if left == 0 else math.inf)


@dataclass(frozen=True)
class RunSummary:
    """What a finished (or stopped) run reports; also written to ``summary.json``.

    Attributes:
        out_dir: the run directory.
        state: final state (``"finished"`` or ``"failed"``).
        stopped: the run was stopped before ``total_steps``.
        steps, episodes: counters at the end.
        wall_time: wall time of this segment, s.
        steps_per_s: mean env steps per second of this segment.
        violation_rate, slack_rate: over all training steps.
        checkpoint: the last checkpoint written.
        evaluation: controller name -> mean metrics (see :func:`sacclf_core.evaluation.summarize`),
            empty when the final evaluation was skipped.
        selection: with policy selection, the step and mean return of the final policy
            (:meth:`~sacclf_core.training.selection.PolicySelection.to_dict`); None without.
    """

    out_dir: Path
    state: str
    stopped: bool
    steps: int
    episodes: int
    wall_time: float
    steps_per_s: float
    violation_rate: float
    slack_rate: float
    checkpoint: Path | None
    evaluation: dict[str, dict[str, float]] = field(default_factory=dict)
    selection: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out_dir"] = str(self.out_dir)
        d["checkpoint"] = None if self.checkpoint is None else str(self.checkpoint)
        return d


__all__ = ["RunStatus", "RunSummary"]
