"""The runner's state that its helpers share: what the run loop's callbacks and the checkpoint code
read and change on a :class:`~sacclf_core.training.runner.Runner`.

:class:`RunState` is a protocol, so that :mod:`~sacclf_core.training.callbacks` and
:mod:`~sacclf_core.training.save_restore` name the runner's interface without importing the
runner, which imports them. Its attributes are the runner's, with the runner's meaning.
"""

from __future__ import annotations

import threading
from collections import deque
from pathlib import Path
from typing import Any, Protocol

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import RunConfig
from sacclf_core.safety import CLFQPFilter
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.telemetry import EpisodeAccumulator, Telemetry
from sacclf_core.training.record import RunRecord
from sacclf_core.training.sacclf import SACCLF
from sacclf_core.training.selection import PolicySelection
from sacclf_core.training.startup import Startup


class RunState(Protocol):
    """The part of a :class:`~sacclf_core.training.runner.Runner` the run loop and a checkpoint use."""

    config: RunConfig
    out_dir: Path
    system: ControlAffineSystem
    clf: QuadraticCLF
    env: Any
    vec_env: Any
    filter: CLFQPFilter
    model: SACCLF
    telemetry: Telemetry
    record: RunRecord | None
    selection: PolicySelection
    n_envs: int
    extra_callbacks: list[Any]

    _lock: threading.Lock
    _run_event: threading.Event
    _stop: threading.Event
    _ckpt_request: threading.Event | None
    _kick: dict[str, Any] | None
    _step: int
    _episodes: int
    _violations: int
    _slack_steps: int
    _last_cost: float
    _rate: deque[tuple[float, int]]
    _step_at_start: int
    _accs: list[EpisodeAccumulator]
    _next_ep: int
    _ep_ids: list[int]
    _restore: dict[str, Any] | None
    _resumed_from: Path | None
    _step_locals: dict[str, Any] | None
    _rollout_offset: tuple[int, int]
    _train_freq: tuple[int, str] | None
    _last_checkpoint: Path | None
    _startup: Startup

    def _apply_pending(self) -> None: ...

    def _write_checkpoint(self) -> Path: ...

    def _on_training_start(self) -> None: ...

    def _on_rollout_end(self) -> None: ...
