"""Who may change a run: the dashboard's access policy (no GUI here; :mod:`app.gate` applies it).

The mode follows from the address the dashboard listens on and whether an operator passcode is set
(``--passcode`` or ``SACCLF_PASSCODE``): ``"open"`` on loopback without one, ``"passcode"`` with one
(generated at start-up by :func:`generate_passcode` beyond loopback), ``"read-only"`` with
``--read-only``. The lock is per browser client and checked on the server for every event; the
passcode is compared with :func:`hmac.compare_digest`, never logged, and wrong attempts lock a
client (and, in bulk, everyone) out for ``lockout_s``. The rules in full:
docs/design-notes.md#app.access.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import threading
import time
from collections.abc import Callable

from sacclf_core.errors import ConfigError, SacClfError

log = logging.getLogger(__name__)

#: environment variable holding the operator passcode.
PASSCODE_ENV = "SACCLF_PASSCODE"
PASSCODE_MIN, PASSCODE_MAX = 4, 256
#: wrong attempts from all clients together within ``lockout_s`` that lock out every client.
GLOBAL_FAILURES = 20
MODES = ("open", "passcode", "read-only")


class AccessDeniedError(SacClfError):
    """A client tried to change the run without operator rights."""


def is_loopback(host: str) -> bool:
    """Whether listening on ``host`` reaches this machine only.

    ``"localhost"`` and every address in 127.0.0.0/8 or ``::1`` are loopback; ``""``, ``"0.0.0.0"``,
    ``"::"`` (all interfaces) and any other name or address are not.
    """
    name = host.strip().strip("[]")
    if name.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def check_passcode(value: str | None, source: str = "--passcode") -> str | None:
    """``value`` if it is a usable passcode, ``None`` if not given.

    Raises:
        ConfigError: empty, shorter than 4 or longer than 256 characters, or with control
            characters. The message names the length found, never the value.
    """
    if value is None:
        return None
    if not isinstance(value, str):
        raise ConfigError(f"{source} must be a string of {PASSCODE_MIN}-{PASSCODE_MAX} characters, "
                          f"got {type(value).__name__}")
    if not PASSCODE_MIN <= len(value) <= PASSCODE_MAX:
        raise ConfigError(f"{source} must be {PASSCODE_MIN}-{PASSCODE_MAX} characters long, "
                          f"got {len(value)} characters")
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise ConfigError(f"{source} must not contain control characters (the value is not shown)")
    return value


class AccessPolicy:
    """Decides, per client, whether GUI events may change the run.

    Args:
        host: the address the server listens on.
        passcode: the operator passcode, or ``None``.
        read_only: nobody may change the run, whatever the address and passcode (``--read-only``).
        max_failures: wrong attempts in a row before a client must wait. [1, 1000].
        lockout_s: the wait, s. [0, 3600].
        clock: monotonic time source, s (tests pass their own).

    Example:
        >>> policy = AccessPolicy(host="0.0.0.0", passcode="s3cret-code")
        >>> policy.mode, policy.may_control(7)
        ('passcode', False)
        >>> policy.unlock(7, "s3cret-code"), policy.may_control(7), policy.may_control(8)
        (True, True, False)
    """

    def __init__(
        self,
        *,
        host: str,
        passcode: str | None,
        read_only: bool = False,
        max_failures: int = 5,
        lockout_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.host = host
        self._secret = None if passcode is None else check_passcode(passcode).encode("utf-8")
        if isinstance(max_failures, bool) or not isinstance(max_failures, int) or not 1 <= max_failures <= 1000:
            raise ConfigError(f"max_failures must be an integer in [1, 1000], got {max_failures!r}")
        if not (isinstance(lockout_s, (int, float)) and math.isfinite(lockout_s) and 0 <= lockout_s <= 3600):
            raise ConfigError(f"lockout_s must be in [0, 3600] s, got {lockout_s!r}")
        self.max_failures = max_failures
        self.lockout_s = float(lockout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._unlocked: set[int] = set()
        self._failures: dict[int, int] = {}
        self._blocked_until: dict[int, float] = {}
        self._recent_failures: list[float] = []  # times of wrong attempts from any client
        self._all_blocked_until = 0.0
        if read_only:
            self.mode = "read-only"
            self._secret = None
        elif self._secret is not None:
            self.mode = "passcode"
        elif is_loopback(host):
            self.mode = "open"
        else:
            self.mode = "read-only"
        #: read-only because ``read_only=True`` was asked for (not for want of a passcode)
        self.forced_read_only = bool(read_only)

    @property
    def read_only(self) -> bool:
        """Nobody can change the run (beyond loopback, no passcode)."""
        return self.mode == "read-only"

    def may_control(self, client_id: int | None) -> bool:
        """Whether an event from ``client_id`` may change the run (``None``: the server itself)."""
        if client_id is None or self.mode == "open":
            return True
        if self.mode == "read-only":
            return False
        with self._lock:
            return client_id in self._unlocked

    def unlock(self, client_id: int, attempt: str) -> bool:
        """Check ``attempt`` against the passcode for ``client_id``; True if it is now unlocked.

        Raises:
            AccessDeniedError: no passcode is configured, or the client must wait after too many
                wrong attempts (the message says how long).
        """
        if self._secret is None:
            raise AccessDeniedError("no operator passcode is configured on this server")
        now = self._clock()
        with self._lock:
            wait = max(self._blocked_until.get(client_id, 0.0), self._all_blocked_until) - now
            if wait > 0:
                raise AccessDeniedError(f"too many wrong passcodes; try again in {math.ceil(wait)} s")
            ok = hmac.compare_digest(attempt.encode("utf-8", "surrogatepass"), self._secret)
            if ok:
                self._unlocked.add(client_id)
                self._failures.pop(client_id, None)
                self._blocked_until.pop(client_id, None)
            else:
                n = self._failures.get(client_id, 0) + 1
                self._failures[client_id] = n
                if n >= self.max_failures:
                    self._failures[client_id] = 0
                    self._blocked_until[client_id] = now + self.lockout_s
                # a new connection is a new client: bound the attempts of all clients together too
                self._recent_failures = [t for t in self._recent_failures if t > now - self.lockout_s] + [now]
                if len(self._recent_failures) >= GLOBAL_FAILURES:
                    self._recent_failures = []
                    self._all_blocked_until = now + self.lockout_s
        log.info("operator unlock %s for client %d", "granted" if ok else "refused", client_id)
        return ok

    def lock(self, client_id: int) -> None:
        """Take operator rights back from ``client_id``."""
        with self._lock:
            self._unlocked.discard(client_id)

    def forget(self, client_id: int) -> None:
        """Drop all state of a disconnected client."""
        with self._lock:
            self._unlocked.discard(client_id)
            self._failures.pop(client_id, None)
            self._blocked_until.pop(client_id, None)

    def describe(self) -> str:
        """One line for the GUI saying who may change the run (never the passcode)."""
        if self.mode == "open":
            return "Controls open: this dashboard listens on loopback only."
        if self.mode == "read-only":
            if is_loopback(self.host) or self.forced_read_only:
                return ("**Read-only dashboard** (started with `--read-only`): nobody can change the run from a "
                        "browser.")
            return (f"**Read-only dashboard.** It listens on `{self.host}` and no operator passcode is "
                    f"configured, so nobody can change the run from a browser. Restart it with "
                    f"`{PASSCODE_ENV}` set (or `--passcode`) to allow an operator.")
        return ("**Viewing only until unlocked.** The controls change the run only from a tab that has "
                "entered the operator passcode (folder *Operator*).")


def generate_passcode() -> str:
    """A random one-time operator passcode (16 URL-safe characters, 96 bits)."""
    import secrets

    return secrets.token_urlsafe(12)


__all__ = [
    "GLOBAL_FAILURES",
    "MODES",
    "PASSCODE_ENV",
    "AccessDeniedError",
    "AccessPolicy",
    "check_passcode",
    "generate_passcode",
    "is_loopback",
]
