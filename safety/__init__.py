"""tiwm.safety: the command gate between the planner and the actuators.

Vehicle limits (a versioned TOML file), the plan check that judges a trajectory's own physics,
and the gate that clamps and rate-limits every control target before it is packed for CAN.
Imports neither the runtime nor the transports: the runtime and the CAN sender are handed a gate.
"""
