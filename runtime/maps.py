"""Maps by (map_id, version) for the loop: cached, and fetched off the loop's thread.

A scene that names a map the runtime has not got must not stall the loop: the fetch (one
bounded Zenoh get on the map key) runs on a background thread, one at a time and at most once
per MAP_RETRY_S per key, and the scene is rejected as map_unavailable meanwhile. Only while no
plans are being served (INIT, WARMING, STALE) does the loop wait for it.
"""

from __future__ import annotations

import threading
import time

from tiwm.io.host.process import named
from tiwm.io.scene.schema import SceneError, decode_map
from tiwm.io.zenoh.transport import fetch_maps

MAP_RETRY_S = 1.0
MAP_FETCH_TIMEOUT_S = 0.5
MAX_TRACKED_KEYS = 64


class MapCache:
    def __init__(self, session, key_expr: str, log=lambda msg: None):
        self.session, self.key_expr, self.log = session, key_expr, log
        self.maps: dict[tuple[str, int], object] = {}
        self.fetches = 0
        self._last_try: dict[tuple[str, int], float] = {}
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def fetching(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def get(self, key: tuple[str, int], wait: bool = False):
        """The map, or None (a fetch may have started); wait=True blocks up to one fetch."""
        with self._lock:
            if key in self.maps:
                return self.maps[key]
            if not self.fetching and time.monotonic() - self._last_try.get(key, -1e9) >= MAP_RETRY_S:
                if len(self._last_try) >= MAX_TRACKED_KEYS:  # bogus ids must not grow memory
                    self._last_try.pop(next(iter(self._last_try)))
                self._last_try[key] = time.monotonic()
                self.fetches += 1
                self._thread = threading.Thread(
                    target=named(self._fetch, "tiwm-map-fetch"), args=(key,), name="tiwm-map-fetch", daemon=True
                )
                self._thread.start()
            thread = self._thread
        if wait and thread is not None:
            thread.join(MAP_FETCH_TIMEOUT_S + 0.5)
        with self._lock:
            return self.maps.get(key)

    def _fetch(self, key: tuple[str, int]) -> None:
        replies = fetch_maps(self.session, self.key_expr, timeout=MAP_FETCH_TIMEOUT_S)
        if not replies:
            self.log(f"tiwm-runtime: map {key[0]} v{key[1]} is not served on {self.key_expr}")
            return
        for data in replies:  # keep whatever is served, even if another map was asked for
            try:
                m = decode_map(data)
            except SceneError as exc:
                self.log(f"tiwm-runtime: rejected map: {exc}")
                continue
            with self._lock:
                self.maps[(m.map_id, m.map_version)] = m
