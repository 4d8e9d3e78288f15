"""What every output does with an INVALID plan (one that failed the plan check): one policy,
`tiwm-runtime --invalid-plan POLICY`, chosen as Autoware's planning validator chooses
(invalid_trajectory_handling_type).

- last_valid (the default; the validator's 2, "publish the last validated trajectory"): CAN's
  control targets stay with the last valid plan until it reaches the sender's hard age limit
  (then none, and the car runs its own minimal-risk manoeuvre); ROS 2 publishes the last valid
  Trajectory again while it is that young, and nothing after.
- stop (the validator's 1, "stop publishing"): CAN's control targets stop at once; ROS 2
  publishes nothing.
- stop_plan ("publish a stop"): CAN's control targets and ROS 2's Trajectory come from a standstill
  plan at the ego, flagged DEGRADED; the command gate brings the car to it within the vehicle limits.

Whatever the policy, the INVALID plan itself is marked, never ordinary: on CAN its frames carry
STATUS INVALID (no receiver follows one), on Zenoh and in the view its status and failed checks.
"""

from __future__ import annotations

import time

import msgspec
import numpy as np

from tiwm.io.plan import Plan, Status
from tiwm.io.scene.schema import Pose, points_to_bytes

SENDER_TARGETS = {"last_valid": "keep", "stop": "none", "stop_plan": "plan"}  # CanSender.submit's targets
POLICIES = tuple(SENDER_TARGETS)
DEFAULT_POLICY = "last_valid"


def sender_targets(policy: str, plan: Plan) -> tuple[str, Plan | None]:
    """For CanSender.submit: where the control targets come from once this plan is sent, and the plan
    they come from when it is not this one."""
    if plan.status != Status.INVALID:
        return "plan", None
    return SENDER_TARGETS[policy], plan.standstill() if policy == "stop_plan" else None


class WithholdInvalid:
    """An output (ROS 2's AutowareOutput) that never carries an INVALID plan as an ordinary one: the
    policy decides what it gets instead. validity_s is the sender's hard plan age limit."""

    def __init__(self, output, policy: str, validity_s: float):
        self.output, self.policy, self.validity_s = output, policy, validity_s
        self.withheld = self.repeated = 0
        self._last: tuple[object, Pose, float] | None = None  # the last valid message, its ego, when

    def plan(self, message, ego: Pose) -> None:
        now = time.monotonic()
        if message.status != Status.INVALID:
            self._last = (message, ego, now)
            self.output.plan(message, ego)
            return
        self.withheld += 1
        if self.policy == "stop_plan":
            zeros = np.zeros((len(message.points) // 8, 2), np.float32)
            stop = msgspec.structs.replace(
                message,
                status=str(Status.DEGRADED),
                points=points_to_bytes(zeros),
                headings=bytes(len(message.headings)),
            )
            self.output.plan(stop, ego)
        elif self.policy == "last_valid" and self._last is not None and now - self._last[2] <= self.validity_s:
            self.repeated += 1
            self.output.plan(self._last[0], self._last[1])

    def status(self, message) -> None:
        self.output.status(message)

    def close(self) -> None:
        if hasattr(self.output, "close"):
            self.output.close()
