"""Check a checkpoint before a run resumes from it, so that a damaged one is refused whole.

:func:`verify_checkpoint` reads every file of a checkpoint directory (``model.zip`` with its CRCs,
``runner.json``, ``filter.json``, a complete ``replay_buffer.pkl`` and, from format 2,
``resume_state.pkl``) before the runner touches the run directory, and raises
:class:`CheckpointError` naming the file, what is wrong and the older complete checkpoints. The
layout is versioned by ``runner.json``'s ``format`` (:data:`CHECKPOINT_FORMAT`). Every check:
docs/design-notes.md#sacclf_core.training.checkpoint.
"""

from __future__ import annotations

import json
import math
import pickle
import pickletools
import zipfile
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError

RUNNER_KEYS = {"step": int, "episodes": int, "violations": int, "slack_steps": int, "env_state": list,
               "env_steps": int}
FILTER_KEYS = {"k_eta": (int, float), "u_prev": list}

#: Version of the checkpoint layout this code writes (and the newest it reads). 1: model.zip,
#: replay_buffer.pkl, runner.json, filter.json. 2: also resume_state.pkl and runner.json "format".
CHECKPOINT_FORMAT = 2
RESUME_STATE = "resume_state.pkl"
#: Top-level keys of resume_state.pkl.
RESUME_KEYS = ("format", "rng", "sb3", "train_freq", "rollout", "pending", "fallbacks", "telemetry")


class CheckpointError(ConfigError):
    """A checkpoint is damaged or incomplete; nothing was loaded from it."""


def verify_checkpoint(ckpt: Path) -> dict[str, Any]:
    """Read and check every file of checkpoint directory ``ckpt``; returns its runner.json.

    Raises:
        CheckpointError: a file is missing, truncated or malformed (the message names it and the
            run's other checkpoints).
    """
    ckpt = Path(ckpt)
    _check_model(ckpt)
    state = _json_object(ckpt, "runner.json", RUNNER_KEYS)
    if state["step"] < 0 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in state["env_state"]):
        raise _error(ckpt, "runner.json", f"step must be >= 0 and env_state finite, got step={state['step']}")
    flt = _json_object(ckpt, "filter.json", FILTER_KEYS)
    if not math.isfinite(flt["k_eta"]):
        raise _error(ckpt, "filter.json", f"k_eta must be finite, got {flt['k_eta']!r}")
    buffer = ckpt / "replay_buffer.pkl"
    if buffer.exists():
        _check_pickle(ckpt, buffer)
    fmt = state.get("format", 1)
    if isinstance(fmt, bool) or not isinstance(fmt, int) or fmt < 1:
        raise _error(ckpt, "runner.json", f"format must be an integer >= 1, got {fmt!r}")
    if fmt > CHECKPOINT_FORMAT:
        raise _error(ckpt, "runner.json", f"has format {fmt}, newer than this version of sacclf reads (formats 1 "
                                          f"to {CHECKPOINT_FORMAT}); resume it with the version that wrote it")
    if fmt >= 2:
        _check_resume_state(ckpt, fmt)
    return state


def _check_resume_state(ckpt: Path, fmt: int) -> None:
    path = ckpt / RESUME_STATE
    if not path.is_file():
        raise _error(ckpt, RESUME_STATE, f"missing (runner.json says format {fmt}, which has one)")
    _check_pickle(ckpt, path)
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)  # the run's own file, complete (checked above)
    except Exception as e:  # a complete stream can still fail to rebuild its objects
        raise _error(ckpt, RESUME_STATE, f"cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise _error(ckpt, RESUME_STATE, f"must hold a dictionary, got {type(data).__name__}")
    missing = [k for k in RESUME_KEYS if k not in data]
    if missing:
        raise _error(ckpt, RESUME_STATE, f"lacks {', '.join(missing)}")
    if data["format"] != fmt:
        raise _error(ckpt, RESUME_STATE, f"has format {data['format']!r} but runner.json says {fmt}")


def _check_model(ckpt: Path) -> None:
    path = ckpt / "model.zip"
    if not path.is_file():
        raise _error(ckpt, "model.zip", "missing")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise _error(ckpt, "model.zip", f"not a readable zip archive ({type(e).__name__}: {e}); "
                                        f"it may be truncated") from None
    if bad is not None:
        raise _error(ckpt, "model.zip", f"member {bad!r} fails its CRC check (the file is corrupted)")
    missing = {"data", "policy.pth"} - names
    if missing:
        raise _error(ckpt, "model.zip", f"lacks {', '.join(sorted(missing))}: truncated (zip finds an archive "
                                        f"nested inside it) or not a stable-baselines3 model")


def _json_object(ckpt: Path, name: str, keys: dict[str, Any]) -> dict[str, Any]:
    path = ckpt / name
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise _error(ckpt, name, "missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _error(ckpt, name, f"not valid JSON ({e}); it may be truncated") from None
    if not isinstance(data, dict):
        raise _error(ckpt, name, f"must hold a JSON object, got {type(data).__name__}")
    for key, typ in keys.items():
        value = data.get(key)
        if isinstance(value, bool) or not isinstance(value, typ):
            raise _error(ckpt, name, f"{key} must be {_type_name(typ)}, got {value!r}")
    return data


def _check_pickle(ckpt: Path, path: Path) -> None:
    """A pickle stream ends with STOP: a truncated file does not (checked without unpickling)."""
    try:
        with open(path, "rb") as f:
            last = None
            for last, _arg, _pos in pickletools.genops(f):  # noqa: B007 (the last opcode is used)
                pass
    except (ValueError, EOFError, OSError, IndexError, KeyError) as e:
        raise _error(ckpt, path.name, f"not a complete pickle ({type(e).__name__}: {e}); it may be truncated") from None
    if last is None or last.name != "STOP":
        raise _error(ckpt, path.name, "not a complete pickle (no STOP opcode); it may be truncated")


def _type_name(typ: Any) -> str:
    names = {int: "an integer", float: "a number", list: "a list"}
    if isinstance(typ, tuple):
        return "a number"
    return names.get(typ, typ.__name__)


def _error(ckpt: Path, name: str, what: str) -> CheckpointError:
    others = sorted(p.name for p in ckpt.parent.glob("step_*")
                    if p.is_dir() and p != ckpt and (p / "model.zip").is_file())
    hint = (f"; the run also has {', '.join(others)} (to resume from one, point checkpoints/latest.json at it)"
            if others else "; the run has no other checkpoint")
    return CheckpointError(f"cannot resume from checkpoint {ckpt}: {name} {what}{hint}")


__all__ = ["CHECKPOINT_FORMAT", "RESUME_KEYS", "RESUME_STATE", "CheckpointError", "verify_checkpoint"]
