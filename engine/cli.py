"""--engine, --precision and their tuning flags, the same in every tool (as python-can keeps can/cli.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .select import ENGINES, PRECISIONS, EngineConfig
from .sessions import default_cache_dir


def add_engine_args(parser: argparse.ArgumentParser, tuning: bool = True) -> None:
    """--engine and --precision; with tuning also --threads, --spin and --cache-dir."""
    g = parser.add_argument_group("inference engine")
    g.add_argument(
        "--engine",
        choices=ENGINES,
        default="auto",
        help="auto: ONNX Runtime's OpenVINO EP where it offers a CPU device, else the faster of its CPU EP "
        "and OpenVINO's own runtime (openvino-native), measured (default auto)",
    )
    g.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="float arithmetic of OpenVINO: auto runs fp32 graphs in f32; bf16 is a measured, "
        "faster mode (docs/benchmark.md)",
    )
    if not tuning:
        return
    g.add_argument("--threads", type=int, default=2, help="inference threads (default 2)")
    g.add_argument("--spin", action="store_true", help="let ONNX Runtime's CPU EP threads spin between ops")
    g.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help=f"where OpenVINO keeps compiled graphs, per bundle (default {default_cache_dir()})",
    )


def config_from_args(args, threads: int | None = None) -> EngineConfig:
    return EngineConfig(
        engine=args.engine,
        precision=args.precision,
        threads=threads if threads is not None else args.threads,
        spinning=getattr(args, "spin", False),
        cache_dir=getattr(args, "cache_dir", None),
    )
