"""tiwm-runtime: plan from Zenoh scenes on the CPU and emit trajectory commands on CAN."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from tiwm.io.bundle import BundleError, load_bundle
from tiwm.io.signing import verify_signature
from tiwm.io.can_bus import CanSender, add_can_args, bus_kwargs, open_bus
from tiwm.io.can_protocol import Protocol
from tiwm.io.signals import stop_event
from tiwm.io.transport import TransportError, add_zenoh_args, config_from_args, open_session
from tiwm.safety.gate import CommandGate, Resolution
from tiwm.safety.limits import LimitsError, load_limits

from .engine import Engine, ThreadConfig
from .loop import DEFAULT_BUDGET_MS, STAGES, Runtime, RuntimeConfig

DEFAULT_BUNDLE = Path("build/tiwm")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tiwm-runtime", description="Receive scenes over Zenoh, plan with a TIWM "
                                "bundle on the CPU within a latency budget, and send plans on CAN.")
    add_zenoh_args(p)
    add_can_args(p)
    p.add_argument("--model", type=Path, default=DEFAULT_BUNDLE, help=f"bundle directory (default {DEFAULT_BUNDLE})")
    p.add_argument("--trusted-key", type=Path, help="Ed25519 public key (PEM): refuse a bundle whose "
                   "manifest.json.sig it did not sign (tiwm-sign; needs the 'signing' extra)")
    p.add_argument("--budget-ms", type=float, default=DEFAULT_BUDGET_MS,
                   help=f"latency budget from scene arrival to plan ready (default {DEFAULT_BUDGET_MS:g} ms)")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (default 2)")
    p.add_argument("--spin", action="store_true", help="let ONNX Runtime threads spin between ops (see README)")
    p.add_argument("--vehicle-limits", type=Path, metavar="FILE",
                   help="vehicle limits (.toml or .json) for the plan check and the command gate; "
                   "default: the packaged conservative passenger-car limits (docs/safety.md)")
    p.add_argument("--max-plan-age-ms", type=float, default=1000.0,
                   help="never send a control target from a plan older than this (default 1000 ms)")
    p.add_argument("--max-rate", type=float, default=20.0, help="highest scene rate the ring is sized for (Hz)")
    p.add_argument("--duration", type=float, help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--stats-json", type=Path, help="write every plan's stage timings and the counters at exit")
    p.add_argument("--quiet", action="store_true", help="no state-change lines")
    return p


def latency_summary(records) -> str:
    if not records:
        return "no plans"
    lines = [f"{'stage':<9}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}"]
    for stage in (*STAGES, "latency_ms"):
        v = np.array([r[stage] for r in records if stage in r])
        if len(v):
            name = "latency" if stage == "latency_ms" else stage
            lines.append(f"{name:<9}{np.percentile(v, 50):9.2f}{np.percentile(v, 99):9.2f}{v.max():9.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = stop_event()
    log = (lambda *a: None) if args.quiet else (lambda msg: print(msg, flush=True))
    log("tiwm-runtime: state INIT")
    try:
        bundle = load_bundle(args.model)
        if args.trusted_key:
            verify_signature(bundle.root, args.trusted_key)
        engine = Engine(bundle, ThreadConfig(intra_op=args.threads, spinning=args.spin))
    except BundleError as exc:
        print(f"tiwm-runtime: error: refusing bundle: {exc}", file=sys.stderr)
        return 2
    try:
        limits = load_limits(args.vehicle_limits)
    except LimitsError as exc:
        print(f"tiwm-runtime: error: vehicle limits: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_session(config_from_args(args))
    except TransportError as exc:
        print(f"tiwm-runtime: error: {exc}", file=sys.stderr)
        return 2
    proto = Protocol(fd=args.fd)
    kw = bus_kwargs(args)
    runtime_ref: list[Runtime] = []
    gate = CommandGate(limits, Resolution(**proto.control_resolution()))
    sender = CanSender(proto, lambda: open_bus(kw), lambda: runtime_ref[0].heartbeat(), gate,
                       actuator_delay_s=limits.actuator.delay_s, max_plan_age_s=args.max_plan_age_ms / 1e3)
    runtime = Runtime(engine, session, sender, proto,
                      RuntimeConfig(vehicle=args.vehicle, budget_ms=args.budget_ms, max_rate_hz=args.max_rate,
                                    limits=limits), log)
    runtime_ref.append(runtime)
    sender.start()
    if args.duration:
        timer_stop = time.monotonic() + args.duration
        import threading

        threading.Thread(target=lambda: (stop.wait(max(0.0, timer_stop - time.monotonic())), stop.set()),
                         daemon=True).start()
    log(f"tiwm-runtime: bundle {bundle.root} ({bundle.precision}, {bundle.short_hash}"
        f"{', signature valid' if args.trusted_key else ''}), "
        f"CAN {kw.get('interface', 'configured')} {'FD' if args.fd else 'classic'}, budget {args.budget_ms:g} ms, "
        f"vehicle limits {limits.name!r} ({limits.short_hash})")
    try:
        runtime.run(stop)
    finally:
        runtime.close()
        sender.stop(final_status=True)
        session.close()
    counters = runtime.counter_snapshot()
    print(f"tiwm-runtime: counters {json.dumps(counters)}", flush=True)
    print("tiwm-runtime: latency summary (scene arrival to plan ready, by stage)\n"
          + latency_summary(list(runtime.records)), flush=True)
    if args.stats_json:
        args.stats_json.write_text(json.dumps({"counters": counters, "rejected": runtime.counters.rejected,
                                               "unplanned": runtime.counters.unplanned,
                                               "sender": sender.stats.__dict__, "records": list(runtime.records)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
