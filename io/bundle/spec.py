"""The model's I/O spec: one immutable description read by every part.

It is written into every bundle's manifest.json. The runtime rasterizes by the bundle's
spec, never by its own defaults. Raster conventions follow nuPlan's RasterFeatureBuilder
(docs/architecture.md, "The spec").
"""

from __future__ import annotations

import json
from typing import Literal

import msgspec

from tiwm.errors import TiwmError

SPEC_VERSION = 1

# What a channel can draw. "map" channels composite map layers in the order given.
ChannelSource = Literal["ego", "agents", "map", "route"]
MapLayerName = Literal["LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK"]
MAP_LAYERS: tuple[str, ...] = ("LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK")


class SpecError(TiwmError, ValueError):
    """A spec that is malformed or that a part cannot serve; the message names the field."""


class MapLayerValue(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    layer: MapLayerName
    value: float


class Channel(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    name: str
    source: ChannelSource
    value: float = 1.0  # drawn value for ego/agents/route channels
    layers: tuple[MapLayerValue, ...] = ()  # map channels: painted in this order, later over earlier


# nuPlan's ego (a Chrysler Pacifica) about its rear axle, the pose a scene carries: the box reaches this
# far ahead of it and behind it, so its centre is (front - rear) / 2 = 1.461 m ahead
EGO_FRONT_M, EGO_REAR_M, EGO_WIDTH_M = 4.049, 1.127, 2.297


class RasterSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    height: int
    width: int
    metres_per_pixel: float
    # nuPlan: ego at the centre, heading up, the ego's left on the image's left.
    ego_row: int
    ego_col: int
    orientation: Literal["nuplan-heading-up"]
    dtype: Literal["float32"]
    value_range: tuple[float, float]
    channels: tuple[Channel, ...]
    ego_length_m: float = EGO_FRONT_M + EGO_REAR_M
    ego_rear_m: float = EGO_REAR_M
    ego_width_m: float = EGO_WIDTH_M
    route_thickness_px: int = 1

    @property
    def radius_m(self) -> tuple[float, float]:
        """Half extents (forward, lateral) in metres."""
        return (self.height * self.metres_per_pixel / 2, self.width * self.metres_per_pixel / 2)


class HistorySpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    frames: int
    stride_s: float
    tolerance_s: float


class TokenSpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    count: int  # N
    dim: int  # D


class TrajectorySpec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    points: int
    dt_s: float
    frame: Literal["ego-newest"]  # ego frame of the newest history frame
    axes: tuple[str, str]  # ("x_forward", "y_left")
    units: Literal["m"]


class Spec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    version: int
    preset: str
    raster: RasterSpec
    history: HistorySpec
    tokens: TokenSpec
    trajectory: TrajectorySpec

    @property
    def channels(self) -> int:
        return len(self.raster.channels)

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        return (self.channels, self.raster.height, self.raster.width)

    def to_dict(self) -> dict:
        return msgspec.to_builtins(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)

    @classmethod
    def from_dict(cls, data: object) -> Spec:
        try:
            spec = msgspec.convert(data, cls)
        except msgspec.ValidationError as exc:
            raise SpecError(f"invalid spec: {str(exc).replace('`$', '`spec')}") from None
        spec.check()
        return spec

    def check(self) -> None:
        """Semantic checks that types alone do not express."""
        r = self.raster
        if self.version != SPEC_VERSION:
            raise SpecError(f"spec.version is {self.version}; this build serves {SPEC_VERSION}")
        if not (16 <= r.height <= 2048 and 16 <= r.width <= 2048):
            raise SpecError(f"spec.raster.height/width {r.height}x{r.width} out of range 16..2048")
        if not 0.01 <= r.metres_per_pixel <= 10:
            raise SpecError(f"spec.raster.metres_per_pixel {r.metres_per_pixel} out of range")
        if not r.channels:
            raise SpecError("spec.raster.channels is empty")
        for i, ch in enumerate(r.channels):
            if ch.source == "map" and not ch.layers:
                raise SpecError(f"spec.raster.channels[{i}].layers: a map channel needs layers")
            if ch.source != "map" and ch.layers:
                raise SpecError(f"spec.raster.channels[{i}].layers: only map channels have layers")
            for v in [ch.value, *(lv.value for lv in ch.layers)]:
                if not r.value_range[0] <= v <= r.value_range[1]:
                    raise SpecError(f"spec.raster.channels[{i}] value {v} outside value_range")
        if self.history.frames < 1 or self.history.stride_s <= 0:
            raise SpecError("spec.history needs frames >= 1 and stride_s > 0")
        if not 0 <= self.history.tolerance_s < self.history.stride_s / 2:
            raise SpecError("spec.history.tolerance_s must be in [0, stride_s/2)")
        if self.tokens.count < 1 or self.tokens.dim < 1:
            raise SpecError("spec.tokens.count and dim must be positive")
        if self.trajectory.points < 1 or self.trajectory.dt_s <= 0:
            raise SpecError("spec.trajectory needs points >= 1 and dt_s > 0")


def _base_raster(channels: tuple[Channel, ...]) -> RasterSpec:
    return RasterSpec(
        height=224,
        width=224,
        metres_per_pixel=0.5,
        ego_row=112,
        ego_col=112,
        orientation="nuplan-heading-up",
        dtype="float32",
        value_range=(0.0, 1.0),
        channels=channels,
    )


def _make(preset: str, channels: tuple[Channel, ...]) -> Spec:
    return Spec(
        version=SPEC_VERSION,
        preset=preset,
        raster=_base_raster(channels),
        history=HistorySpec(frames=4, stride_s=0.5, tolerance_s=0.05),
        tokens=TokenSpec(count=16, dim=256),
        trajectory=TrajectorySpec(points=80, dt_s=0.1, frame="ego-newest", axes=("x_forward", "y_left"), units="m"),
    )


def _map(name: str, *layers: tuple[MapLayerName, float]) -> Channel:
    return Channel(name=name, source="map", layers=tuple(MapLayerValue(layer, v) for layer, v in layers))


PRESETS: dict[str, Spec] = {
    # TIWM's layer list: separate map channels.
    "tiwm": _make(
        "tiwm",
        (
            Channel("ego", "ego"),
            Channel("agents", "agents"),
            _map("lane", ("LANE", 1.0)),
            _map("intersection", ("INTERSECTION", 1.0)),
            _map("stop_line", ("STOP_LINE", 1.0)),
            _map("crosswalk", ("CROSSWALK", 1.0)),
            Channel("baseline", "route"),
        ),
    ),
    # nuPlan's RasterFeatureBuilder preset: [ego, agents, roadmap, baseline].
    "nuplan": _make(
        "nuplan",
        (
            Channel("ego", "ego"),
            Channel("agents", "agents"),
            _map("roadmap", ("LANE", 1.0), ("INTERSECTION", 1.0), ("STOP_LINE", 0.5), ("CROSSWALK", 0.5)),
            Channel("baseline", "route"),
        ),
    ),
}
DEFAULT_PRESET = "tiwm"


def preset(name: str) -> Spec:
    try:
        return PRESETS[name]
    except KeyError:
        raise SpecError(f"unknown spec preset {name!r}; choose one of {sorted(PRESETS)}") from None
