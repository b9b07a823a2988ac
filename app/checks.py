"""What a client may send the dashboard: run settings it offers, and run paths inside the runs directory.

:func:`resolve_run_path` is the only way a path typed into the GUI reaches the worker: it
accepts run directories (and a run's latest checkpoint) inside the runs directory only, after
resolving ``..`` and symbolic links. :func:`check_setting` accepts only the values a dropdown or
checkbox offers (a client can send any value over the websocket).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError


class PathRefusedError(ConfigError):
    """A run path given in the GUI is not a run inside the runs directory."""


def check_setting(name: str, value: Any, envs: tuple[str, ...] | None = None) -> str | None:
    """``None`` if ``value`` is one the run-setting widget ``name`` offers, else the reason.

    ``envs``: the environment dropdown's options (default the built-in systems)."""
    from app.controls import CLF_OPTIONS, ENV_OPTIONS

    allowed: dict[str, tuple[Any, ...]] = {"env": ENV_OPTIONS if envs is None else tuple(envs), "clf": CLF_OPTIONS,
                                           "bias": (True, False)}
    if name not in allowed:
        return f"unknown run setting {name!r}; allowed: {', '.join(allowed)}"
    if isinstance(value, bool) != (name == "bias") or value not in allowed[name]:
        return f"{name} must be one of {', '.join(map(repr, allowed[name]))}, got {value!r}"
    return None


def resolve_run_path(runs_dir: Path, text: str) -> Path:
    """The run directory that ``text`` names, if it lies inside ``runs_dir``.

    ``text`` is relative to ``runs_dir`` (or absolute). ``..`` and symbolic links are resolved
    first, so neither can lead out. A run's checkpoint directory (``<run>/checkpoints/step_N``)
    is accepted if it is the run's latest complete one (the only one a run resumes from) and
    maps to its run directory.

    Raises:
        PathRefusedError: empty, outside ``runs_dir``, missing, or not a run directory; the message
            names the path given and the runs directory.
    """
    from sacclf_core.training.record import latest_checkpoint

    root = Path(runs_dir).resolve()
    raw = (text or "").strip()
    where = f"a run directory inside the runs directory {root}"
    if not raw or "\x00" in raw:
        raise PathRefusedError(f"run path must be {where}, got {raw!r}")
    candidate = Path(raw).expanduser()
    if not candidate.is_absolute():
        candidate = root / candidate
    try:
        resolved = candidate.resolve(strict=True)
    except (OSError, RuntimeError):
        raise PathRefusedError(f"run path must be {where}; {raw!r} does not exist") from None
    if resolved == root or not resolved.is_relative_to(root):
        raise PathRefusedError(f"run path must be {where}, got {raw!r} (resolves to {resolved})")
    if not resolved.is_dir():
        raise PathRefusedError(f"run path must be {where}, got {raw!r}, which is not a directory")
    if (resolved / "config.json").is_file():
        return resolved
    run = resolved.parent.parent
    if resolved.parent.name == "checkpoints" and run.is_relative_to(root) and (run / "config.json").is_file():
        latest = latest_checkpoint(run)
        if latest is not None and latest.resolve() == resolved:
            return run
        raise PathRefusedError(f"run path {raw!r} is a checkpoint but not the run's latest complete one "
                          f"({None if latest is None else latest.name}); a run resumes from its latest")
    raise PathRefusedError(f"run path must be {where}, got {raw!r}, which holds no config.json")


__all__ = ["PathRefusedError", "check_setting", "resolve_run_path"]
