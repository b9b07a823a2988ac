"""A small client of viser's websocket protocol, for the dashboard tests and the load benchmark (not shipped).

It does what a browser tab does on the wire, without a browser: connects with the
``viser-v<version>`` subprotocol, decodes every frame the server sends (zstd-compressed msgpack
windows of messages), keeps the GUI state it learns (each element's type, label, value, props,
by uuid), and sends ``GuiUpdateMessage`` for slider moves, text input and button clicks.

Frames are decoded as they arrive, so a client that keeps up shows the server is answering;
:attr:`WsClient.frames` and :attr:`WsClient.bytes` count what arrived.

Example (with a dashboard on port 8080)::

    with WsClient("ws://127.0.0.1:8080") as c:
        c.wait_for(lambda: c.find("eta0") is not None, 10)
        c.set_value(c.find("eta0"), 0.3)
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec.msgpack
import zstandard

#: what a browser sends first: its viewport camera (a 640 x 480 view from +z).
CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0],
          "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640,
          "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 1.0, 0.0]}


@dataclass
class GuiElement:
    """What a client knows of one GUI element."""

    uuid: str
    type: str
    label: str | None
    value: Any = None
    props: dict[str, Any] = field(default_factory=dict)


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one server frame (see viser's ``_message_producer`` for the layout)."""
    size = int.from_bytes(frame[0:8], "little")
    clen = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + clen], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


class WsClient:
    """One websocket client of a viser server, run in its own thread and event loop.

    Args:
        url: ``ws://127.0.0.1:<port>``.
        version: viser version to announce (default: the installed one).
        keep_messages: keep every decoded message in :attr:`messages` (tests); off for load runs.
    """

    def __init__(self, url: str, *, version: str | None = None, keep_messages: bool = False) -> None:
        if version is None:
            import importlib.metadata

            version = importlib.metadata.version("viser")
        self.url = url
        self.version = version
        self.keep_messages = keep_messages
        self.elements: dict[str, GuiElement] = {}
        self.notifications: list[dict[str, Any]] = []
        self.messages: list[dict[str, Any]] = []
        self.frames = 0
        self.bytes = 0
        self.last_frame_t = 0.0
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._ws: Any = None
        self._connected = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viser-ws-client", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> WsClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self, timeout: float = 20.0) -> WsClient:
        self._thread.start()
        if not self._connected.wait(timeout):
            raise TimeoutError(f"could not connect to {self.url} within {timeout} s: {self.error}")
        if self.error is not None:
            raise ConnectionError(f"could not connect to {self.url}: {self.error}")
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Send a close frame and wait for the client's thread to end (the server sees a disconnect)."""
        if self._ws is not None and not self._closed.is_set():
            # Not waited on through the future: the loop stops as soon as the reader ends.
            with contextlib.suppress(RuntimeError):
                asyncio.run_coroutine_threadsafe(self._ws.close(), self._loop)
        self._thread.join(timeout)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()
            self._closed.set()
            self._connected.set()

    async def _main(self) -> None:
        from websockets.asyncio.client import connect

        try:
            async with connect(self.url, subprotocols=[f"viser-v{self.version}"], max_size=None,
                               open_timeout=20, close_timeout=2) as ws:
                self._ws = ws
                # viser registers a client (and routes its GUI events) after its first camera message.
                await ws.send(msgspec.msgpack.encode(CAMERA))
                self._connected.set()
                async for frame in ws:
                    if isinstance(frame, bytes):
                        self._on_frame(frame)
        except Exception as e:  # connection refused or dropped: reported to the caller
            if not self._connected.is_set() or not self._closed.is_set():
                self.error = e

    # ------------------------------------------------------------------ receiving
    def _on_frame(self, frame: bytes) -> None:
        msgs = decode_frame(frame)
        with self._lock:
            self.frames += 1
            self.bytes += len(frame)
            self.last_frame_t = time.monotonic()
            for m in msgs:
                self._apply(m)
                if self.keep_messages:
                    self.messages.append(m)

    def _apply(self, m: dict[str, Any]) -> None:
        kind = m.get("type", "")
        if kind == "GuiUpdateMessage":
            el = self.elements.get(m["uuid"])
            if el is not None:
                for k, v in m["updates"].items():
                    if k == "value":
                        el.value = v
                    else:
                        el.props[k] = v
        elif kind == "GuiRemoveMessage":
            self.elements.pop(m.get("uuid", ""), None)
        elif kind.startswith("Gui") and "uuid" in m and isinstance(m.get("props"), dict):
            props = dict(m["props"])
            self.elements[m["uuid"]] = GuiElement(m["uuid"], kind, props.get("label"), m.get("value"), props)
        elif "Notification" in kind:
            self.notifications.append(m)

    # ------------------------------------------------------------------ queries
    def find(self, label: str, kind: str | None = None) -> str | None:
        """uuid of the newest element with this label (and message type), or ``None``."""
        with self._lock:
            for el in reversed(list(self.elements.values())):
                if el.label == label and (kind is None or el.type == kind):
                    return el.uuid
        return None

    def value(self, uuid: str) -> Any:
        with self._lock:
            return self.elements[uuid].value

    def prop(self, uuid: str, name: str) -> Any:
        with self._lock:
            return self.elements[uuid].props.get(name)

    def markdown_containing(self, text: str) -> bool:
        """Whether a markdown element whose content contains ``text`` is present."""
        with self._lock:
            return any(text in str(el.props.get("_markdown", el.props.get("content", "")))
                       for el in self.elements.values())

    def notified(self, text: str) -> bool:
        with self._lock:
            return any(text in str(n) for n in self.notifications)

    @staticmethod
    def wait_for(predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(period)
        return predicate()

    # ------------------------------------------------------------------ sending
    def send(self, message: dict[str, Any], timeout: float = 10.0) -> None:
        data = msgspec.msgpack.encode(message)
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(timeout)

    def set_value(self, uuid: str, value: Any) -> None:
        """What a tab sends when the user moves a slider or edits a text box."""
        with self._lock:
            el = self.elements.get(uuid)
            if el is not None:
                el.value = value
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def click(self, uuid: str) -> None:
        """What a tab sends when the user clicks a button."""
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": True}})


__all__ = ["GuiElement", "WsClient", "decode_frame"]
