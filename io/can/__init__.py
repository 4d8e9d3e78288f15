"""tiwm.io.can: the CAN protocol, the DBC, packing with E2E, receiving, bus load, the sender and tiwm-canmon."""
