"""A screenshot of a page in headless Chromium, over the DevTools protocol.

For the viewer's browser test and its README picture: ``chromium --screenshot`` alone cannot wait
for a websocket app to receive its scene, so this starts Chromium with remote debugging on
127.0.0.1, loads the page, waits until a WebGL canvas exists and a settling time has passed (or
a page condition holds), hides transient notifications (viser warns about software WebGL,
which is what a machine without a GPU has) and captures the page.

Chromium comes from the system (Debian: ``apt-get install chromium``); :func:`find_chromium`
says whether there is one.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

__all__ = ["ChromiumError", "find_chromium", "screenshot", "png_stats"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class ChromiumError(RuntimeError):
    """Chromium is missing, did not start, or the page could not be captured."""


def find_chromium() -> str | None:
    """Path of a Chromium or Chrome executable on PATH (or ``$CHROMIUM``), or None."""
    env = os.environ.get("CHROMIUM")
    if env and Path(env).is_file():
        return env
    for n in _NAMES:
        p = shutil.which(n)
        if p:
            return p
    return None


class _Cdp:
    def __init__(self, ws_url: str, timeout: float):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=64 * 1024 * 1024, open_timeout=timeout)
        self.next_id = 0
        self.timeout = timeout

    def call(self, method: str, **params):
        self.next_id += 1
        mid = self.next_id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ChromiumError(f"no answer to {method} within {self.timeout:.0f} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise ChromiumError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r.get("result", {}).get("value")

    def close(self):
        self.ws.close()


def _devtools_port(proc: subprocess.Popen, timeout: float) -> int:
    """Read Chromium's stderr until it says where DevTools listen."""
    found: dict[str, int] = {}
    lines: list[str] = []

    def reader():
        for raw in proc.stderr:  # type: ignore[union-attr]
            line = raw.decode(errors="replace")
            lines.append(line)
            if "DevTools listening on ws://" in line and "port" not in found:
                found["port"] = int(line.split("ws://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
        found.setdefault("eof", 1)

    threading.Thread(target=reader, daemon=True).start()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "port" in found:
            return found["port"]
        if "eof" in found or proc.poll() is not None:
            break
        time.sleep(0.05)
    raise ChromiumError("Chromium did not start: " + ("".join(lines[-5:]).strip() or "no output"))


def screenshot(url: str, out: str | Path, *, size: tuple[int, int] = (1280, 800), settle: float = 3.0,
               ready: str | None = None, timeout: float = 60.0, chromium: str | None = None,
               hide_notifications: bool = True) -> Path:
    """Load ``url`` in headless Chromium and write a PNG screenshot of the page.

    Parameters
    ----------
    url : str
    out : Path
        PNG to write.
    size : (int, int)
        Window width and height, pixels.
    settle : float
        Seconds to wait once the page has a canvas (and ``ready`` holds), for the scene to arrive
        and render.
    ready : str, optional
        A JavaScript expression; the capture waits until it is truthy.
    timeout : float
        Overall limit, seconds.
    chromium : str, optional
        Executable (default :func:`find_chromium`).

    Raises
    ------
    ChromiumError
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise ChromiumError("no Chromium found (Debian: apt-get install chromium)")
    out = Path(out)
    t_end = time.monotonic() + timeout
    with tempfile.TemporaryDirectory(prefix="fillmass-chromium-") as profile:
        proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
             "--use-angle=swiftshader", f"--window-size={size[0]},{size[1]}", "--hide-scrollbars",
             "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", f"--user-data-dir={profile}",
             "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        cdp = None
        try:
            port = _devtools_port(proc, max(1.0, t_end - time.monotonic()))
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                targets = json.load(r)
            page = next((t for t in targets if t.get("type") == "page"), None)
            if page is None:
                raise ChromiumError("Chromium has no page target")
            cdp = _Cdp(page["webSocketDebuggerUrl"], timeout=max(5.0, t_end - time.monotonic()))
            cdp.call("Page.enable")
            cdp.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1,
                     mobile=False)
            cdp.call("Page.navigate", url=url)
            cond = "document.querySelector('canvas') !== null" + (f" && !!({ready})" if ready else "")
            while not cdp.evaluate(cond):
                if time.monotonic() > t_end:
                    raise ChromiumError(f"{url}: no canvas" + (f" / {ready!r} not true" if ready else "")
                                        + f" within {timeout:.0f} s")
                time.sleep(0.2)
            time.sleep(min(settle, max(0.0, t_end - time.monotonic())))
            if hide_notifications:
                cdp.evaluate("document.querySelectorAll('[class*=\"Notification-root\"]')"
                             ".forEach(e => e.style.display = 'none'); true")
                time.sleep(0.3)
            shot = cdp.call("Page.captureScreenshot", format="png")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(base64.b64decode(shot["data"]))
        finally:
            if cdp is not None:
                try:
                    cdp.close()
                except Exception:
                    pass
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return out


def png_stats(path: str | Path, *, box: tuple[int, int, int, int] | None = None) -> dict:
    """Pixel statistics of a PNG (or of ``box = (left, top, right, bottom)`` in it): the grey
    level's standard deviation, the number of distinct colours, and the share of the most common
    colour — a blank canvas has a tiny deviation and one colour covering nearly everything."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        a = np.asarray(im.convert("RGB"))
    if box is not None:
        left, top, right, bottom = box
        a = a[top:bottom, left:right]
    flat = a.reshape(-1, 3)
    codes = (flat[:, 0].astype(np.int64) << 16) | (flat[:, 1].astype(np.int64) << 8) | flat[:, 2]
    _, counts = np.unique(codes, return_counts=True)
    grey = flat.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return {"width": int(a.shape[1]), "height": int(a.shape[0]), "std": float(grey.std()),
            "mean": float(grey.mean()), "colors": int(len(counts)), "top_share": float(counts.max() / len(codes))}
