"""What the loop is handed: each seam as a typing.Protocol, so that the real parts (Zenoh or ROS 2
inputs, the CAN sender, the map caches) and the tests' fakes are held to the same faces."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from tiwm.io.bundle.manifest import Bundle
from tiwm.io.bundle.spec import Spec
from tiwm.io.can.protocol import Frame
from tiwm.io.plan import Plan
from tiwm.io.scene.schema import MapData, Pose
from tiwm.safety.gate import CommandGate

from .sender import SEND_WITHIN_S, SenderStats


class SceneSource(Protocol):
    """Received payloads, the bound source's first (tiwm.io.zenoh.transport.SourceQueues)."""

    @property
    def received(self) -> int: ...

    @property
    def dropped(self) -> int: ...

    def get(self, timeout: float | None = None) -> tuple[bytes, int, int, str | None] | None: ...

    def pending(self) -> int: ...

    def prefer(self, source: str | None) -> None: ...

    def counts(self) -> dict[str, int]: ...


class MapSource(Protocol):
    """Maps by (map id, version); None while one is not (yet) available (tiwm.runtime.maps.MapCache)."""

    def get(self, key: tuple[str, int], wait: bool = False) -> MapData | None: ...


class Outputs(Protocol):
    """Where plans and status go besides CAN (tiwm.io.zenoh.transport.Publishers, tiwm.io.ros2.bridge)."""

    def plan(self, message, ego: Pose) -> None: ...

    def status(self, message) -> None: ...


class Sender(Protocol):
    """The CAN side (tiwm.runtime.sender.CanSender): send() hands a plan's frames to the bus driver on the
    loop's thread, for a bounded time, and the sender's own thread sends whatever is left."""

    @property
    def stats(self) -> SenderStats: ...

    @property
    def gate(self) -> CommandGate: ...

    @property
    def last_control(self) -> dict: ...

    def send(
        self,
        plan: Plan,
        frames: list[Frame],
        ready_monotonic: float,
        age_at_ready_s: float = 0.0,
        targets: str = "plan",
        target_plan: Plan | None = None,
        within_s: float = SEND_WITHIN_S,
    ) -> None: ...

    def withdraw(self) -> None: ...


class PlanModel(Protocol):
    """A bundle's encoder and planner on an engine (tiwm.runtime.model.Model)."""

    @property
    def spec(self) -> Spec: ...

    @property
    def bundle(self) -> Bundle: ...

    @property
    def name(self) -> str: ...

    @property
    def precision(self) -> str: ...

    def encode(self, bev: np.ndarray) -> np.ndarray: ...

    def plan(self, tokens: np.ndarray) -> np.ndarray: ...

    def warm_up(self, runs: int = 5, stop=None, idle_s: float = 0.0) -> list[float]: ...

    @property
    def export_tick_ms(self) -> float | None: ...

    def describe(self) -> str: ...
