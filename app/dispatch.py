"""GUI events handled one at a time, in the order the server received them, with their own values.

viser runs a plain ``def`` callback in a thread pool and hands it the widget handle, not the
value the message carried. Two slider messages that arrive close together are then handled in
no set order, each reading whatever value the shared widget holds when its thread runs: a slower
thread can apply an older value after a newer one, and a value another tab sent a moment later
(perhaps a locked viewer's, about to be undone) can be applied under this tab's name.

:class:`OrderedEvents` fixes both. For an event from a browser it registers an ``async``
callback, which viser awaits on its event loop right after it stored that message's value, so
the value read there is the message's own; the callback only puts (handler, value, client) on a
queue, and one thread runs the handlers in queue order. A value set on the server
(``handle.value = ...``) still reaches its handler at once, in the caller's thread, as before.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

#: ``handler(value, client)``; ``client`` is the viser ClientHandle (``None`` for the server).
Handler = Callable[[Any, Any], None]


class OrderedEvents:
    """One FIFO worker thread for the GUI events of one server (see the module docstring)."""

    def __init__(self, name: str = "sacclf-gui-events") -> None:
        self._queue: queue.SimpleQueue[tuple[Handler, Any, Any] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self.handled = 0

    def connect(self, handle: Any, handler: Handler, *, button: bool = False) -> None:
        """Route ``handle``'s updates (or clicks) to ``handler(value, client)``."""

        def from_server(event: Any) -> None:
            if event.client is None:
                handler(None if button else event.target.value, None)

        async def from_client(event: Any) -> None:
            if event.client is not None:
                self._queue.put((handler, None if button else event.target.value, event.client))

        if button:
            handle.on_click(from_client)
        else:
            handle.on_update(from_server)
            handle.on_update(from_client)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            handler, value, client = item
            try:
                handler(value, client)
            except Exception:  # one bad event must not stop the others
                log.exception("GUI event handler failed")
            self.handled += 1

    def drain(self, timeout: float = 10.0) -> bool:
        """Wait until every event queued so far has been handled (for tests); True if so."""
        done = threading.Event()
        self._queue.put((lambda _v, _c: done.set(), None, None))
        return done.wait(timeout)

    def close(self) -> None:
        """Stop the worker thread after the events already queued."""
        self._queue.put(None)
        self._thread.join(5.0)


__all__ = ["OrderedEvents"]
