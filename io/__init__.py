"""tiwm.io: the contracts between the parts, one subpackage per concern.

bundle/  model bundles: the manifest, the model's I/O spec, Ed25519 signatures
scene/   the scene schema (the runtime's input on the wire) and the rasterizer
zenoh/   sessions and keys, the bounded subscriber, the map queryable, plan and status messages
can/     the CAN protocol: the DBC, packing with E2E, receiving, bus load, the sender, tiwm-canmon
ros2/    ROS 2 over Zenoh: Autoware's messages, rmw_zenoh's keys, attachments and tokens, tiwm-ros2-play
recording MCAP recordings: the channels, their schemas, the writer and the reader
host/    the host process: signals, thread names, scheduling, progress output, network namespaces
"""
