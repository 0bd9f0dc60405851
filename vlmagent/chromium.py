"""Drive headless Chromium over the DevTools protocol: load a page, press keys, screenshot.

The episode viewer's browser test and ``scripts/viewer_screenshot.py`` (the README's
screenshot) use it. It talks to Chromium through ``--remote-debugging-pipe``: Chromium
reads DevTools commands from file descriptor 3 and writes replies to 4, each a JSON
message ended by a NUL byte. That needs only the standard library (no websocket client,
no Playwright, no driver binary) and no TCP port, so runs beside each other on one
machine cannot collide; ``--remote-debugging-port`` would need both a websocket client
and a free port. A real key press is ``Input.dispatchKeyEvent``, delivered to the page
as a trusted keyboard event (a URL fragment would not exercise the key handling).
"""

from __future__ import annotations

import base64
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

#: Names the Chromium binary goes by (Debian's package installs ``chromium``).
BINARIES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

#: DOM key names -> Windows virtual key codes (Chromium needs both for non-text keys).
KEY_CODES = {"ArrowLeft": 37, "ArrowUp": 38, "ArrowRight": 39, "ArrowDown": 40,
             "Home": 36, "End": 35, "PageUp": 33, "PageDown": 34}


def find_chromium() -> str | None:
    """The path of a Chromium binary on PATH, or None."""
    for name in BINARIES:
        path = shutil.which(name)
        if path:
            return path
    return None


class DevToolsError(RuntimeError):
    """Chromium did not start, closed the pipe, or answered a command with an error."""


class Chromium:
    """One headless Chromium with one page, as a context manager.

    >>> with Chromium(width=1200, height=900) as browser:  # doctest: +SKIP
    ...     browser.open(Path("report.html"))
    ...     browser.press("ArrowRight")
    ...     png = browser.screenshot()
    """

    def __init__(self, *, width: int = 1280, height: int = 900, timeout: float = 30.0,
                 binary: str | None = None) -> None:
        self.binary = binary or find_chromium()
        if self.binary is None:
            raise DevToolsError("no Chromium binary on PATH (Debian: apt-get install chromium)")
        self.width, self.height, self.timeout = int(width), int(height), float(timeout)
        self._proc: subprocess.Popen[bytes] | None = None
        self._profile: tempfile.TemporaryDirectory[str] | None = None
        self._to_browser = self._from_browser = -1
        self._buf = b""
        self._next_id = 0
        self._events: list[dict[str, Any]] = []
        self.session: str | None = None

    # ---------------------------------------------------------------- process
    def __enter__(self) -> Chromium:
        try:
            self.start()
        except BaseException:
            self.close()  # no browser or profile left behind by a failed start
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def start(self) -> None:
        """Start Chromium and attach to its page."""
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def child_fds() -> None:
            # Onto 3 and 4 via fresh descriptors: dup2 makes the copies inheritable, and
            # going through dup() avoids clobbering a pipe end that already sits on 3 or 4.
            r, w = os.dup(to_browser_r), os.dup(from_browser_w)
            os.dup2(r, 3)
            os.dup2(w, 4)

        # A profile of its own: never share (or lock) another Chromium's.
        self._profile = tempfile.TemporaryDirectory(prefix="vlmagent-chromium-")
        args = [
            self.binary, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
            "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
            "--remote-debugging-pipe", f"--user-data-dir={self._profile.name}",
            f"--window-size={self.width},{self.height}", "about:blank",
        ]
        try:
            # Its own process group, so that a forced stop also ends its renderers.
            self._proc = subprocess.Popen(args, preexec_fn=child_fds, close_fds=False,
                                          start_new_session=True, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        finally:  # the child's ends: only the child keeps them open
            os.close(to_browser_r)
            os.close(from_browser_w)
        targets = self.call("Target.getTargets")["targetInfos"]
        pages = [t for t in targets if t.get("type") == "page"]
        target = pages[0]["targetId"] if pages else self.call(
            "Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget",
                                 {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable")
        self.call("Emulation.setDeviceMetricsOverride", {
            "width": self.width, "height": self.height, "deviceScaleFactor": 1,
            "mobile": False})

    def close(self) -> None:
        """Close the browser (politely, then by force) and remove its profile."""
        if self._proc is not None:
            try:
                self.call("Browser.close", session=False, timeout=5)
            except DevToolsError:
                pass
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait()
            self._proc = None
        for fd in (self._to_browser, self._from_browser):
            if fd >= 0:
                os.close(fd)
        self._to_browser = self._from_browser = -1
        if self._profile is not None:
            self._profile.cleanup()
            self._profile = None

    # ---------------------------------------------------------------- protocol
    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DevToolsError("Chromium did not answer in time")
            ready, _, _ = select.select([self._from_browser], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._from_browser, 1 << 16)
            if not chunk:
                raise DevToolsError("Chromium closed the DevTools pipe")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, params: dict[str, Any] | None = None, *,
             session: bool = True, timeout: float | None = None) -> dict[str, Any]:
        """Send one DevTools command (to the page's session unless ``session=False``) and
        return its result; events that arrive meanwhile are kept for :meth:`wait_event`."""
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session and self.session is not None:
            msg["sessionId"] = self.session
        try:
            os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        except OSError as err:
            raise DevToolsError(f"Chromium is gone ({err})") from None
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise DevToolsError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})
            if "method" in reply:
                self._events.append(reply)

    def wait_event(self, method: str, timeout: float | None = None) -> dict[str, Any]:
        """The next event ``method`` (one that already arrived counts)."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            for i, event in enumerate(self._events):
                if event["method"] == method:
                    return self._events.pop(i).get("params", {})
            self._events.append(self._read_message(deadline))

    # ---------------------------------------------------------------- page
    def open(self, path: Path) -> None:
        """Load a local file and wait for its load event."""
        self._events = [e for e in self._events if e["method"] != "Page.loadEventFired"]
        self.call("Page.navigate", {"url": Path(path).resolve().as_uri()})
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (JSON-able values)."""
        out = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                             "awaitPromise": True})
        if "exceptionDetails" in out:
            raise DevToolsError(f"script failed: {out['exceptionDetails'].get('text')}")
        return out.get("result", {}).get("value")

    def press(self, key: str) -> None:
        """Press and release one key (a DOM key name: ``ArrowRight``, ``n``, ...)."""
        event: dict[str, Any] = {"key": key, "code": key}
        if key in KEY_CODES:
            event["windowsVirtualKeyCode"] = KEY_CODES[key]
        elif len(key) == 1:
            event.update(text=key, code=f"Key{key.upper()}" if key.isalpha() else key,
                         windowsVirtualKeyCode=ord(key.upper()))
        self.call("Input.dispatchKeyEvent", {"type": "keyDown", **event})
        self.call("Input.dispatchKeyEvent", {"type": "keyUp", **event})

    def screenshot(self) -> bytes:
        """A PNG of the viewport."""
        # One animation frame first, so a change the last key made is painted.
        self.evaluate("new Promise(r => requestAnimationFrame(() => r(true)))")
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        return base64.b64decode(data)
