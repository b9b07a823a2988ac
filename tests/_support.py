"""Helpers shared by several test modules (importable: pytest puts ``tests/`` on ``sys.path``)."""

from __future__ import annotations

import socket

#: SAC overrides for real but tiny training runs: updates start after 40 steps on 8x8 networks.
TINY = ["sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8", "sac.buffer_size=5000"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
