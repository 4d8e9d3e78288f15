"""tiwm.view: what the runtime sees, plans and sends, watched from outside in its own process: a live
Foxglove view (tiwm-view) and the CAN bus monitor with its independent limits check (tiwm-canmon).

tiwm-view subscribes to the vehicle's scene, map, plan and status keys and serves the Foxglove WebSocket
protocol through foxglove-sdk; `--mcap` records the same channels. The runtime gains no work and
no dependency from it: it only reads what the runtime publishes anyway.
"""
