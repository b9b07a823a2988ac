"""``python -m app.healthcheck``: is the dashboard of this container up? (the Docker HEALTHCHECK)

It reads the port file that ``sacclf-dashboard --port-file`` (``SACCLF_PORT_FILE``) writes once
it listens, so it probes the port really served: viser takes the next free port when the one asked
for is busy, and a presenter may pass ``--port 9000``; a fixed port would report such a container
unhealthy or, under ``--network host``, probe some other program. Exit status 0 when the page
answers 200 within the timeout, 1 otherwise, with one line saying why (``docker inspect`` keeps it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.request
from collections.abc import Sequence
from pathlib import Path

#: as in :mod:`app.__main__` (not imported from there: that would import the package, numba and all,
#: in a check that runs every few seconds)
PORT_FILE_ENV = "SACCLF_PORT_FILE"


def check(port_file: Path, timeout: float) -> str:
    """The URL that answered; raises ``RuntimeError`` saying what is wrong otherwise."""
    try:
        info = json.loads(port_file.read_text())
        url = f"http://{info['host']}:{int(info['port'])}/"
    except FileNotFoundError:
        raise RuntimeError(f"{port_file} does not exist: the dashboard is not listening (yet)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RuntimeError(f"{port_file}: unreadable port file: {e}") from None
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            body = response.read(4096)
            status = response.status
    except OSError as e:
        raise RuntimeError(f"{url}: {e}") from None
    if status != 200 or b"<html" not in body.lower():
        raise RuntimeError(f"{url}: HTTP {status}, not the dashboard's page")
    return url


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.healthcheck", description=__doc__.splitlines()[0])
    default = os.environ.get(PORT_FILE_ENV)
    ap.add_argument("--port-file", type=Path, default=Path(default) if default else None,
                    help=f"the dashboard's port file (default ${PORT_FILE_ENV})")
    ap.add_argument("--timeout", type=float, default=4.0, help="seconds to wait for the page (default 4)")
    args = ap.parse_args(argv)
    if args.port_file is None:
        print(f"unhealthy: no --port-file and {PORT_FILE_ENV} is not set", file=sys.stderr)
        return 1
    try:
        url = check(args.port_file, args.timeout)
    except RuntimeError as e:
        print(f"unhealthy: {e}", file=sys.stderr)
        return 1
    print(f"healthy: {url} answers")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
