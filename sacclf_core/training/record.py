"""The run directory: config, per-episode metrics, decimated step traces, events, checkpoints.

Layout of a run directory::

    config.json           the resolved RunConfig
    episodes.csv          one EpisodeRecord per training episode
    steps.jsonl           every ``trace_decimate``-th StepRecord
    events.jsonl          start, first step, certificate, parameter changes, pauses, resumes, checkpoints, errors
    evaluations.jsonl     periodic evaluations during training
    tb/part<N>/           TensorBoard scalars and progress.csv of each (resumed) segment
    checkpoints/step_<S>/ model.zip (SB3), filter.json (k_eta, u_prev, params), runner.json, replay_buffer.pkl,
                          resume_state.pkl (random streams, SB3 counters, the pending step; see resume_state)
    checkpoints/latest.json   which checkpoint is the newest complete one
    certificate.json, summary.json   the certified region at the (last) start (SAC-CLF runs); the final evaluation
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.certify import certify, start_states
from sacclf_core.errors import ConfigError, SacClfError
from sacclf_core.telemetry import EpisodeRecord, StepRecord

log = logging.getLogger(__name__)

KEEP_CHECKPOINTS = 3
#: the certificate a run computes at its start (:func:`record_certificate`): whether the start
#: states lie in the certified region, on a budget (the level it certifies stays sound; ``sacclf
#: check`` searches further, and for the eta0 that holds every start)
START_CERTIFICATE = {"starts": 200, "resolution": 1 / 32, "max_cells": 300, "samples": 0, "eta_search": False}

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def run_name(env: str) -> str:
    """``env`` as it may stand in a run directory's name: readable, and safe for rsync, scp and
    Windows. The import path of a user's system, ``pkg.mod:Class``, becomes ``pkg.mod.Class``; any
    other character outside letters, digits, ``.``, ``_`` and ``-`` becomes ``-``.

    Example:
        >>> run_name("examples.pvtol:PVTOL"), run_name("nct")
        ('examples.pvtol.PVTOL', 'nct')
    """
    name = _UNSAFE.sub("-", str(env).replace(":", ".")).strip(".-")
    return name or "system"


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file and a rename (never half-written)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_default)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def check_run_dir(out_dir: Path, *, resume: bool, overwrite: bool) -> None:
    """Whether ``out_dir`` may become (or continue) a run directory; reads, writes nothing.

    Raises:
        ConfigError: the directory holds files and neither ``resume`` nor ``overwrite`` is set;
            ``resume`` without a checkpoint there; ``overwrite`` of a directory that is not a run;
            both flags at once.
    """
    if resume and overwrite:
        raise ConfigError("resume and overwrite exclude each other; choose one")
    exists = out_dir.exists() and any(out_dir.iterdir()) if out_dir.is_dir() else out_dir.exists()
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"run directory {out_dir} exists and is not a directory")
    if resume:
        if latest_checkpoint(out_dir) is None:
            raise ConfigError(f"cannot resume {out_dir}: it holds no complete checkpoint "
                              f"(checkpoints/latest.json missing)")
        return
    if exists and not overwrite:
        raise ConfigError(f"run directory {out_dir} already exists; pass overwrite (--overwrite) to replace it "
                          f"or resume (--resume {out_dir}) to continue it")
    if exists and overwrite and not (out_dir / "config.json").is_file():
        raise ConfigError(f"refusing to overwrite {out_dir}: it holds files but is not a run directory "
                          f"(no config.json)")


def prepare_run_dir(out_dir: Path, *, resume: bool, overwrite: bool) -> None:
    """Check ``out_dir`` (:func:`check_run_dir`), then create it (emptied first with ``overwrite``)."""
    check_run_dir(out_dir, resume=resume, overwrite=overwrite)
    if resume:
        return
    if overwrite and out_dir.is_dir() and any(out_dir.iterdir()):
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)


def latest_checkpoint(out_dir: Path) -> Path | None:
    """The newest complete checkpoint directory of a run, or ``None``."""
    pointer = out_dir / "checkpoints" / "latest.json"
    if not pointer.is_file():
        return None
    try:
        name = json.loads(pointer.read_text())["dir"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return None
    path = out_dir / "checkpoints" / name
    return path if (path / "model.zip").is_file() else None


def load_config_dict(out_dir: Path) -> dict[str, Any]:
    """The ``config.json`` of a run directory."""
    path = out_dir / "config.json"
    if not path.is_file():
        raise ConfigError(f"{out_dir} is not a run directory: config.json missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path} is not valid JSON: {e}") from e


class RunRecord:
    """Appends to the files of one run directory; safe to call from several threads."""

    def __init__(self, out_dir: Path, *, trace_decimate: int) -> None:
        self.out_dir = out_dir
        self.trace_decimate = trace_decimate
        self._lock = threading.Lock()
        new_csv = not (out_dir / "episodes.csv").exists()
        self._episodes = open(out_dir / "episodes.csv", "a", newline="")  # noqa: SIM115 (closed in close())
        self._episodes_csv = csv.writer(self._episodes)
        if new_csv:
            self._episodes_csv.writerow(EpisodeRecord.fields())
        self._steps = open(out_dir / "steps.jsonl", "a")  # noqa: SIM115
        self._events = open(out_dir / "events.jsonl", "a")  # noqa: SIM115
        self._evals = open(out_dir / "evaluations.jsonl", "a")  # noqa: SIM115
        self._last_flush = time.monotonic()

    def event(self, kind: str, step: int, **data: Any) -> dict[str, Any]:
        """Append one event (flushed at once) and return it."""
        rec = {"event": kind, "step": int(step), "time": time.time(), **data}
        line = json.dumps(_clean(rec), default=_default)
        with self._lock:
            self._events.write(line + "\n")
            self._events.flush()
        return rec

    def step(self, record: StepRecord) -> None:
        line = json.dumps(record.to_dict())
        with self._lock:
            self._steps.write(line + "\n")
            self._maybe_flush()

    def episode(self, record: EpisodeRecord) -> None:
        row = ["" if v is None else v for v in record.to_dict().values()]
        with self._lock:
            self._episodes_csv.writerow(row)
            self._episodes.flush()
            self._maybe_flush()

    def evaluation(self, step: int, results: dict[str, Any]) -> None:
        line = json.dumps(_clean({"step": int(step), **results}), default=_default)
        with self._lock:
            self._evals.write(line + "\n")
            self._evals.flush()

    def flush(self) -> None:
        with self._lock:
            for f in (self._episodes, self._steps, self._events, self._evals):
                f.flush()

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush > 2.0:
            self._steps.flush()
            self._last_flush = now

    def close(self) -> None:
        with self._lock:
            for f in (self._episodes, self._steps, self._events, self._evals):
                if not f.closed:
                    f.close()


def read_episodes_csv(path: Path) -> list[EpisodeRecord]:
    """Parse ``episodes.csv`` back into records (for resume and for the dashboard)."""
    if not path.is_file():
        return []
    out: list[EpisodeRecord] = []
    types = {f: (int if f in ("episode", "step", "length") else bool if f == "terminated" else float)
             for f in EpisodeRecord.fields()}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                vals: dict[str, Any] = {}
                for k, t in types.items():
                    v = row.get(k, "")
                    if t is bool:
                        vals[k] = v == "True"
                    elif v in ("", None):
                        vals[k] = math.nan if t is float else 0
                    else:
                        vals[k] = t(float(v)) if t is int else t(v)
                out.append(EpisodeRecord(**vals))
            except (TypeError, ValueError):
                log.warning("skipping unreadable row in %s: %s", path, row)
    return out


def truncate_after(out_dir: Path, step: int) -> None:
    """Drop trace lines and episode rows past ``step`` (written after the checkpoint a resume starts from)."""
    steps = out_dir / "steps.jsonl"
    if steps.is_file():
        keep = []
        with open(steps) as f:
            for line in f:
                try:
                    if json.loads(line)["step"] <= step:
                        keep.append(line if line.endswith("\n") else line + "\n")
                except (json.JSONDecodeError, KeyError, TypeError):
                    continue  # a line cut short by a kill
        _rewrite(steps, "".join(keep))
    episodes = out_dir / "episodes.csv"
    if episodes.is_file():
        with open(episodes, newline="") as f:
            rows = list(csv.reader(f))
        if rows:
            header, body = rows[0], rows[1:]
            col = header.index("step") if "step" in header else None
            kept = [r for r in body if col is not None and len(r) == len(header) and _as_int(r[col]) <= step]
            tmp = episodes.with_name(episodes.name + ".tmp")
            with open(tmp, "w", newline="") as f:
                csv.writer(f).writerows([header, *kept])
            os.replace(tmp, episodes)


def _as_int(text: str) -> float:
    try:
        return int(text)
    except ValueError:
        return math.inf


def _rewrite(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def prune_checkpoints(ckpt_root: Path, keep_dir: Path) -> None:
    """Keep the newest ``KEEP_CHECKPOINTS`` checkpoints; only ``keep_dir`` keeps its replay buffer."""
    dirs = sorted(p for p in ckpt_root.glob("step_*") if p.is_dir())
    for p in dirs[:-KEEP_CHECKPOINTS]:
        if p != keep_dir:
            shutil.rmtree(p, ignore_errors=True)
    for p in dirs:
        if p != keep_dir:
            (p / "replay_buffer.pkl").unlink(missing_ok=True)


def record_certificate(runner: Any) -> dict[str, Any]:
    """Certify the region of a SAC-CLF run at its start, up to its start states' largest V
    (:data:`START_CERTIFICATE`), write ``certificate.json``, and log a warning when start states
    lie outside it. Returns the ``certificate`` event's data (empty for plain SAC); a certificate
    that cannot be computed is logged, never raised. The runner calls it on a thread of its own,
    beside training (:meth:`~sacclf_core.training.startup.Startup.certify`).
    """
    cfg = runner.config
    if not cfg.use_filter:
        return {}
    try:
        system, clf = runner.system, runner.clf
        starts = int(START_CERTIFICATE["starts"])
        v_max = max(clf.V(system.error(x)) for x in start_states(system, starts))
        cert = certify(system, clf, runner.filter.params, dt=runner.filter.dt, c_limit=max(v_max, 1e-12),
                       **START_CERTIFICATE)  # type: ignore[arg-type]
    except (SacClfError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        log.warning("the certified region was not computed: %s: %s", type(e).__name__, e)
        return {"certificate": {"error": f"{type(e).__name__}: {e}"}}
    record = cert.to_dict()
    write_json_atomic(runner.out_dir / "certificate.json", record)
    if not cert.all_inside:
        budget = " (the search stopped at its budget: sacclf check searches further)" \
            if cert.stopped_by in ("max_cells", "resolution") else ""
        log.warning("%.1f%% of the start states lie outside the certified region V(e) <= %.4g of the %s condition "
                    "at eta0 = %g%s: the filter's guarantee does not cover them without slack; "
                    "sacclf check --env %s prints the eta0 that holds every start and what to change",
                    100.0 * (1.0 - cert.share_inside), cert.c_star, cert.condition, cert.eta0, budget, cfg.env.name)
    return {"certificate": {k: record[k] for k in ("condition", "eta0", "c_star", "c_limit", "share_inside",
                                                           "stopped_by", "time_s")}}
