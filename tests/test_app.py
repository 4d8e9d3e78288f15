"""The real Foxglove app (the open-source Foxglove Studio 1.48, prebuilt, in headless Chromium driven by
playwright-core) against tiwm-view beside a real runtime: every /view/* channel subscribed, no player
problem, the status panel showing the state, the plots with points, the image panels with pixels.

Studio 1.48 offers only the subprotocol foxglove.websocket.v1 and foxglove-sdk 0.30's server accepts only
foxglove.sdk.v1 (the same protocol under another name), so the app connects through tests/app/relay.py.
The app and Chromium come from scripts/setup-app (outside the clone); without them the test says why."""

from __future__ import annotations

import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port, spawn, spawn_router, stop

from tiwm.io.host.netns import wait_listening
from tiwm.io.plan import State

pytestmark = [pytest.mark.system, pytest.mark.browser]
pytest.importorskip("foxglove")
HERE = Path(__file__).parent
APP_VERSIONS = "studio-base-1.48.0_react-17.0.2_playwright-core-1.49.1"  # as scripts/setup-app keys it
VIEW_TOPICS = {
    "/view/raster",
    "/view/planned",
    "/view/scene",
    "/view/plan",
    "/view/control",
    "/view/status",
    "/view/timings",
}
SECONDS = 25


def _app_dir() -> Path:
    default = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tiwm" / "foxglove-app" / APP_VERSIONS
    return Path(os.environ.get("TIWM_APP_DIR") or default)


def _needs_the_app() -> Path:
    app = _app_dir()
    if not shutil.which("chromium"):
        pytest.skip("Chromium is not installed (scripts/setup-app installs Debian's where it can)")
    if not shutil.which("node"):
        pytest.skip("Node.js is not installed: playwright-core needs it")
    if not (app / ".installed").is_file():
        pytest.skip(f"the Foxglove app is not installed in {app} (scripts/setup-app)")
    return app


class _Files(http.server.SimpleHTTPRequestHandler):
    """tests/app at /, the app's node_modules at /node_modules/."""

    def __init__(self, *a, app: Path, **kw):
        self.app = app
        super().__init__(*a, **kw)

    def translate_path(self, path: str) -> str:
        path = path.split("?", 1)[0]
        if path.startswith("/node_modules/"):
            return str(self.app) + path
        return str(HERE / "app") + path

    def log_message(self, *args) -> None:
        pass


def test_the_foxglove_app_shows_every_view_channel_without_a_problem(int8_bundle, tmp_path):
    app = _needs_the_app()
    sys.path.insert(0, str(HERE / "app"))
    from relay import Relay

    bundle, _ = int8_bundle
    files = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Files, app=app))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    router = spawn_router(ep)
    procs, relay = [], None
    try:
        view = spawn("tiwm-view", "--zenoh", ep, "--model", str(bundle), "--port", str(port))
        procs.append(view)
        wait_listening(f"tcp/127.0.0.1:{port}")
        procs.append(spawn("tiwm-runtime", "--zenoh", ep, "--model", str(bundle)))
        time.sleep(2.0)
        procs.append(
            spawn("tiwm-scenes", "--zenoh", ep, "--rate", "10", "--count", str(10 * (SECONDS + 20)), "--quiet")
        )
        relay = Relay(f"ws://127.0.0.1:{port}")
        url = f"http://127.0.0.1:{files.server_address[1]}/index.html?ds=foxglove-websocket&ds.url=ws://127.0.0.1:{relay.port}"
        shot = tmp_path / "app.png"
        res = subprocess.run(
            ["node", str(HERE / "app" / "drive.js"), url, str(shot), str(SECONDS)],
            capture_output=True,
            text=True,
            timeout=SECONDS + 120,
            env=dict(os.environ, NODE_PATH=str(app / "node_modules")),
        )
        assert res.returncode == 0, res.stderr[-3000:]
        seen = json.loads(res.stdout)
        subscribed = set(relay.subscribed)
    finally:
        if relay is not None:
            relay.close()
        results = [stop(p, 20) for p in reversed(procs)]
        stop(router)
        files.shutdown()
    assert all("Traceback" not in err for _, _, err in results), [r[2][-1500:] for r in results]
    assert seen["appError"] is None, seen["appError"]
    # the app subscribed to every channel the view offers, and lists no problem with any of them
    assert subscribed >= VIEW_TOPICS, subscribed
    assert seen["problemsTab"] == "Problems" and "No problems found" in seen["problemsText"], seen["problemsText"][
        :2000
    ]
    text = seen["text"]
    # the status panel (RawMessages on /view/status.state) shows the runtime's state
    status = re.search(r"tiwm\.Status @ [0-9.]+ sec\s+(\w+)", text)
    assert status and status.group(1) in {s.value for s in State} - {"INIT", "STOPPED"}, text[:3000]
    # the plots show a latest value in their legends: points, not an empty chart
    for path in ("/view/timings.encode_ms", "/view/timings.latency_ms", "/view/control.speed_mps"):
        value = re.search(re.escape(path) + r"\s+(-?[0-9.]+)", text)
        assert value and float(value.group(1)) >= 0, (path, text[:3000])
    # the image panels and the 3D view have pixels: many colours in each canvas of the screenshot
    import cv2

    image = cv2.imread(str(shot))
    scale = image.shape[1] / 1600
    colours = []
    for c in seen["canvases"]:
        x, y, w, h = (int(round(v * scale)) for v in (c["x"], c["y"], c["w"], c["h"]))
        region = image[y : y + h, x : x + w].reshape(-1, 3)
        colours.append(len(np.unique(region[:: max(1, len(region) // 20000)], axis=0)))
    # a blank panel has one to three colours; the plainest drawn one, the raster of a straight lane, 27
    assert len(colours) >= 5 and sorted(colours)[-5] > 10, (seen["canvases"], colours)
    (tmp_path / "seen.json").write_text(json.dumps({"subscribed": sorted(subscribed), "colours": colours}))
    if os.environ.get("TIWM_APP_SCREENSHOT"):  # docs/view-app.png comes from here
        shutil.copy(shot, os.environ["TIWM_APP_SCREENSHOT"])
