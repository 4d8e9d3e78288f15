"""What a closed-loop run keeps: the ego at every world step, the agents at every scene, the plans
off the bus, and the run's MCAP (its scenes, the map, the runtime's plans and status on Zenoh, and
the ego on /sim/ego). arrays() is what history.npz stores and the score is computed from."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from tiwm.io.recording import RecordingWriter
from tiwm.io.scene.schema import Scene
from tiwm.io.zenoh.messages import decode_status
from tiwm.io.zenoh.transport import BoundedSubscriber
from tiwm.world.synthetic import SIM_DT

from .metrics import Agents

EGO_SCHEMA = {
    "type": "object",
    "title": "tiwm.sim.Ego",
    "properties": {
        k: {"type": "number"}
        for k in ("t_s", "x", "y", "yaw", "speed_mps", "accel_mps2", "curvature_per_m", "target_speed_mps")
    }
    | {"mrm": {"type": "boolean"}, "runtime_state": {"type": "string"}, "engaged": {"type": "boolean"}},
}
RUNTIME_OUTPUTS: tuple[Literal["plan", "status"], ...] = ("plan", "status")  # its Zenoh topics, recorded


class History:
    def __init__(self, rec: RecordingWriter, outputs: dict[str, BoundedSubscriber], wall0_ns: int, lead_in_s: float):
        self.rec, self.outputs, self.wall0_ns, self.lead_in_s = rec, outputs, wall0_ns, lead_in_s
        self.rows: list[tuple] = []  # per world step: t, x, y, yaw, v, a, kappa, mrm, engaged, target speed
        self.samples: list[tuple[int, list]] = []  # (step, agents) at each scene
        self.received_plans: list[dict] = []

    def step(self, row: tuple) -> None:
        self.rows.append(row)

    def agents(self, step: int, agents: list) -> None:
        self.samples.append((step, agents))

    def scene(self, payload: bytes, scene: Scene, step: int) -> None:
        self.rec.add("scene", int(step * SIM_DT * 1e9), payload, publish_ns=scene.header.capture_time_ns)

    def plan(self, plan, arrival_s: float) -> None:
        self.received_plans.append(
            {"t_s": arrival_s, "scene_seq": plan.scene_seq, "status": str(plan.status), "points": plan.points}
        )

    def ego(self, now, pose, speed, accel, kappa, target_speed, mrm, state, engaged) -> None:
        self.rec.add_json(
            "/sim/ego",
            int(now * 1e9),
            {
                "t_s": now - self.lead_in_s,
                "x": pose[0],
                "y": pose[1],
                "yaw": pose[2],
                "speed_mps": speed,
                "accel_mps2": accel,
                "curvature_per_m": kappa,
                "target_speed_mps": target_speed if math.isfinite(target_speed) else -1.0,
                "mrm": mrm,
                "runtime_state": state,
                "engaged": engaged,
            },
        )

    def runtime_outputs(self, wait_s: float = 0.0):
        """The runtime's plans and status into the recording; the newest status decoded, or None."""
        newest = None
        for kind in RUNTIME_OUTPUTS:
            sub = self.outputs[kind]
            timeout = wait_s if kind == "status" else 0
            while (item := sub.get(timeout=timeout)) is not None:
                self.rec.add(kind, item[2] - self.wall0_ns, item[0])
                if kind == "status":
                    newest = decode_status(item[0])
                timeout = 0
        return newest

    def arrays(self, expert: np.ndarray) -> dict[str, np.ndarray]:
        """The ego each step, the expert, and the agents at each scene (id, pedestrian, x, y, yaw,
        length, width, speed; NaN-padded)."""
        rows = np.array(self.rows, dtype=float)
        width = max((len(ag) for _, ag in self.samples), default=0)
        agents = np.full((len(self.samples), width, 8), np.nan)
        for i, (_, ag) in enumerate(self.samples):
            a = agents_of(ag)
            agents[i, : len(ag)] = np.stack([a.id, a.vru, a.x, a.y, a.yaw, a.length, a.width, a.speed], axis=1)
        steps = np.array([k for k, _ in self.samples])
        return {"rows": rows, "expert": expert[: len(rows)], "agents": agents, "agent_steps": steps}


def agents_of(agents: list) -> Agents:
    n = len(agents)
    get = lambda f: np.array([getattr(a, f) for a in agents], float) if n else np.zeros(0)  # noqa: E731
    return Agents(
        id=np.array([a.id for a in agents], int) if n else np.zeros(0, int),
        vru=np.array([a.type == "pedestrian" for a in agents], bool) if n else np.zeros(0, bool),
        x=get("x"),
        y=get("y"),
        yaw=get("yaw"),
        length=get("length"),
        width=get("width"),
        speed=np.hypot(get("vx"), get("vy")),
    )
