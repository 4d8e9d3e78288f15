"""A frame-forwarding relay for Foxglove Studio 1.48, which offers only the subprotocol
`foxglove.websocket.v1`, to foxglove-sdk 0.30's server, which accepts only `foxglove.sdk.v1`. The
protocol is the same; only the name differs. Every frame passes unchanged both ways; the client's
subscriptions are noted, so that the test can tell which channels the app subscribed to."""

from __future__ import annotations

import json
import threading

APP_SUBPROTOCOL, SDK_SUBPROTOCOL = "foxglove.websocket.v1", "foxglove.sdk.v1"


class Relay:
    def __init__(self, upstream_url: str, host: str = "127.0.0.1"):
        from websockets.sync.server import serve

        self.upstream_url = upstream_url
        self.channels: dict[int, str] = {}  # channel id -> topic, from the server's advertisements
        self.subscribed: set[str] = set()
        self.clients = 0
        self._lock = threading.Lock()
        self._server = serve(self._handle, host, 0, subprotocols=[APP_SUBPROTOCOL])
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, client) -> None:
        from websockets.sync.client import connect

        with self._lock:
            self.clients += 1
        with connect(self.upstream_url, subprotocols=[SDK_SUBPROTOCOL], max_size=None) as upstream:
            done = threading.Event()

            def down():  # server -> app
                try:
                    for frame in upstream:
                        if isinstance(frame, str):
                            self._note_server(frame)
                        client.send(frame)
                except Exception:
                    pass
                done.set()

            threading.Thread(target=down, daemon=True).start()
            try:
                for frame in client:  # app -> server
                    if isinstance(frame, str):
                        self._note_client(frame)
                    upstream.send(frame)
            except Exception:
                pass
            done.wait(1.0)

    def _note_server(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "advertise":
            with self._lock:
                self.channels.update({c["id"]: c["topic"] for c in msg["channels"]})

    def _note_client(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "subscribe":
            with self._lock:
                self.subscribed.update(self.channels.get(s["channelId"], "?") for s in msg["subscriptions"])

    def close(self) -> None:
        self._server.shutdown()
