"""Headless Chromium driven over its DevTools protocol on a pipe (``--remote-debugging-pipe``): no websocket, no
download, only the distribution's ``chromium`` (``apt-get install chromium``).

``open_page(path)`` loads a local HTML file, waits until ``ready_js`` is true, and returns what rendered: the
console errors and uncaught exceptions, the URLs it requested, the load and ready times, and a way to evaluate JavaScript and take
screenshots. ``python tests/browser.py REPORT.html [SHOT.png]`` prints the timings (docs/benchmarks.md).
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser")


def chromium_path() -> str | None:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class DevTools:
    """One Chromium process; commands and events as NUL-separated JSON on fds 3 (in) and 4 (out)."""

    def __init__(self, binary: str, width: int = 1280, height: int = 900):
        self.profile = tempfile.mkdtemp(prefix="chromium-profile-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        args = [binary, "--headless=new", "--remote-debugging-pipe", "--no-sandbox", "--disable-gpu-sandbox",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                "--allow-file-access-from-files", f"--window-size={width},{height}",
                f"--user-data-dir={self.profile}", "about:blank"]

        def wire():
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self.proc = subprocess.Popen(args, preexec_fn=wire, pass_fds=(3, 4), stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            if time.monotonic() > deadline:
                raise TimeoutError("no answer from chromium")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError(f"chromium closed its pipe (exit status {self.proc.poll()})")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_browser, self._from_browser):
            os.close(fd)
        shutil.rmtree(self.profile, ignore_errors=True)


@dataclass
class Page:
    tools: DevTools
    session: str
    load_s: float = 0.0
    ready_s: float = 0.0
    errors: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)

    def evaluate(self, expression: str):
        result = self.tools.send("Runtime.evaluate", {"expression": expression, "returnByValue": True},
                                 self.session)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")

    def screenshot(self, selector: str | None = None) -> bytes:
        params = {"format": "png"}
        if selector:
            box = self.evaluate(f"(function(){{var r=document.querySelector({json.dumps(selector)})"
                                ".getBoundingClientRect();return [r.left+window.scrollX,r.top+window.scrollY,"
                                "r.width,r.height];})()")
            params["clip"] = dict(zip(("x", "y", "width", "height"), box), scale=1)
            params["captureBeyondViewport"] = True
        return base64.b64decode(self.tools.send("Page.captureScreenshot", params, self.session)["data"])

    def collect_errors(self) -> list[str]:
        """Console errors and uncaught exceptions since the last call (and the URLs requested, in ``requests``)."""
        mine = [e for e in self.tools.events if e.get("sessionId") == self.session]
        self.tools.events = [e for e in self.tools.events if e.get("sessionId") != self.session]
        for event in mine:
            method, params = event.get("method"), event.get("params", {})
            if method == "Network.requestWillBeSent":
                self.requests.append(params["request"]["url"])
            elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                self.errors.append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
            elif method == "Runtime.exceptionThrown":
                details = params["exceptionDetails"]
                self.errors.append(details.get("exception", {}).get("description", details.get("text", "")))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                self.errors.append(params["entry"].get("text", ""))
        return self.errors


def open_page(tools: DevTools, path: Path, ready_js: str, timeout: float = 60.0) -> Page:
    """Open ``path`` in a new tab and wait until ``ready_js`` evaluates true (or ``timeout`` passes)."""
    target = tools.send("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = tools.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
    page = Page(tools, session)
    for domain in ("Runtime", "Log", "Page", "Network"):
        tools.send(f"{domain}.enable", session=session)
    start = time.monotonic()
    tools.send("Page.navigate", {"url": Path(path).resolve().as_uri()}, session)
    while page.evaluate("document.readyState") != "complete":
        if time.monotonic() - start > timeout:
            raise TimeoutError(f"{path}: not loaded after {timeout} s")
        time.sleep(0.05)
    page.load_s = time.monotonic() - start
    while not page.evaluate(ready_js):
        if time.monotonic() - start > timeout:
            raise TimeoutError(f"{path}: {ready_js} still false after {timeout} s")
        time.sleep(0.05)
    page.ready_s = time.monotonic() - start
    page.collect_errors()
    return page


if __name__ == "__main__":
    report = Path(sys.argv[1])
    binary = chromium_path()
    if binary is None:
        sys.exit("chromium not found (apt-get install chromium)")
    tools = DevTools(binary)
    try:
        page = open_page(tools, report, "document.body.dataset.scenesReady >= 1")
        print(f"{report}: {report.stat().st_size / 2**20:.1f} MiB, loaded in {page.load_s:.2f} s, "
              f"3D view drawn {page.ready_s:.2f} s after navigation, console errors: {len(page.errors)}")
        if len(sys.argv) > 2:
            Path(sys.argv[2]).write_bytes(page.screenshot())
    finally:
        tools.close()
