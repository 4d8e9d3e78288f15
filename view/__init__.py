"""tiwm.view: a live Foxglove view of what the runtime sees and plans (tiwm-view), in its own process.

It subscribes to the vehicle's scene, map, plan and status keys and serves the Foxglove WebSocket
protocol through foxglove-sdk; `--mcap` records the same channels. The runtime gains no work and
no dependency from it: it only reads what the runtime publishes anyway.
"""
