"""tiwm.io: the contracts between the parts, one subpackage per concern.

bundle/  model bundles: the manifest, the model's I/O spec, Ed25519 signatures
scene/   the scene schema (the runtime's input on the wire) and the rasterizer
zenoh/   sessions and keys, the bounded subscriber, the map queryable, plan and status messages
can/     the CAN protocol: the DBC, packing with E2E, receiving, bus load, the sender, tiwm-canmon
sim/     the synthetic world, training sequences, recordings, tiwm-scenes and tiwm-record
host/    the host process: signals, thread names, scheduling, progress output, network namespaces
"""
