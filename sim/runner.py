"""tiwm-sim: closed-loop scenarios, each in its own network namespace with its own router, planner
process and CAN bus, run by an existing engine (concurrent.futures here; Ray on a cluster, see
docs/closed-loop.md), scored as nuPlan scores planners.

    tiwm-sim --scenarios 100 --planners runtime,expert,constant_velocity,stand_still --modes NR,R

On 2 cores run one runtime scenario at a time (--workers 1, the default): the runtime's latency is
part of what is scored. Baselines take little CPU and may run several at once (--baseline-workers).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tiwm.errors import TiwmError, boundary
from tiwm.io.bundle.manifest import MANIFEST, sha256_file
from tiwm.io.host import netns
from tiwm.io.host.progress import Progress

from .cluster import BASELINE_CPUS, RUNTIME_CPUS
from .lockstep import CLOCKS
from .results import configuration, finished_runs
from .scenario import FAULTS, PLANNERS, SEEDS_FROM, ExpertLog, Scenario, held_out

DEFAULT_BUNDLE = Path("build/tiwm-int8")
RUN_TIMEOUT_S = 300.0
SWEEP_LATENCIES_S = (0.05, 0.1, 0.2)  # --sweep: added to the declared latency (lockstep) or the scene's (wall)


@dataclass(frozen=True)
class Clock:
    """How a run keeps time: `lockstep` (simulated time, the default for scoring) with the declared
    latency from capture to the first control target, or `wall` (real time, as on a vehicle)."""

    kind: str = "lockstep"
    latency_ms: float = 0.0

    def args(self) -> list[str]:
        return [f"--clock={self.kind}", f"--latency-ms={self.latency_ms:g}"]


def run_one(
    scenario: Scenario,
    bundle: Path | None,
    out: Path,
    runtime_args: tuple[str, ...] = (),
    logs: Path | None = None,
    clock: Clock = Clock(),
) -> dict:
    """One scenario in a fresh private network namespace; its result document."""
    args = scenario_command(scenario, bundle, out, runtime_args, logs) + clock.args()
    res = netns.run_in_namespace(netns.command(args), timeout=RUN_TIMEOUT_S)
    path = out / "result.json"
    if res.returncode != 0 or not path.is_file():
        return {"name": scenario.name, "scenario": scenario.to_dict(), "error": res.stderr[-3000:] or "no result"}
    return json.loads(path.read_text())


def scenario_command(
    scenario: Scenario, bundle: Path | None, out: Path, runtime_args: tuple[str, ...] = (), logs: Path | None = None
) -> list[str]:
    """The command line of python -m tiwm.sim.closed_loop for one scenario."""
    args = [
        sys.executable,
        "-m",
        "tiwm.sim.closed_loop",
        "--scenario",
        json.dumps(scenario.to_dict()),
        "--out",
        str(out),
    ]
    if bundle is not None:
        args += ["--bundle", str(bundle)]
    if logs is not None:
        args += ["--logs", str(logs)]
    return args + [f"--runtime-arg={a}" for a in runtime_args]  # '=': the values are options themselves


def threads(n: int) -> concurrent.futures.Executor:
    """The local engine: n threads, each waiting on its scenario's own process."""
    return concurrent.futures.ThreadPoolExecutor(n)


def run_all(
    scenarios: list[Scenario],
    bundle: Path | None,
    out_dir: Path,
    workers: int = 1,
    baseline_workers: int = 4,
    runtime_args: tuple[str, ...] = (),
    progress: bool = True,
    executor: Callable[[int, int], concurrent.futures.Executor] = lambda n, cpus: threads(n),
    logs: Path | None = None,
    done: dict[str, dict] | None = None,
    clock: Clock = Clock(),
) -> list[dict]:
    """Every scenario, runtime scenarios `workers` at a time and baselines `baseline_workers` at a time.

    `executor(n, cpus)` makes the engine that runs them: any concurrent.futures.Executor, for n at
    once of cpus each (threads here, each waiting on its scenario's own process; Ray's, from
    tiwm.sim.cluster, where the cluster decides how many run at once). run_one is the unit of work:
    one scenario, its own namespace, router, runtime process and buses, its files under out_dir.
    `done` holds results kept from an earlier, interrupted run (by name); those do not run again."""
    done = done or {}
    results: list[dict] = [done[s.name] for s in scenarios if s.name in done]
    runtime = [s for s in scenarios if s.planner == "runtime" and s.name not in done]
    others = [s for s in scenarios if s.planner != "runtime" and s.name not in done]
    with Progress(total=len(scenarios), desc="closed-loop scenarios", enabled=progress, initial=len(results)) as bar:
        for group, n, cpus in ((others, baseline_workers, BASELINE_CPUS), (runtime, workers, RUNTIME_CPUS)):
            with executor(max(1, n), cpus) as pool:
                futures = [pool.submit(run_one, s, bundle, out_dir / s.name, runtime_args, logs, clock) for s in group]
                for f in concurrent.futures.as_completed(futures):
                    results.append(f.result())
                    bar.update(1)
    return results


def summarize(results: list[dict]) -> dict:
    """Per configuration: the mean score (CLS) and each metric's mean, collisions, manoeuvres, states."""
    out: dict[str, dict] = {}
    for r in results:
        out.setdefault(configuration(r), {"results": []})["results"].append(r)
    for name, group in out.items():
        ok = [r for r in group.pop("results") if "error" not in r]
        group["scenarios"] = len(ok)
        group["errors"] = sum(1 for r in results if configuration(r) == name and "error" in r)
        if not ok:
            continue
        scores = np.array([r["score"] for r in ok])
        group["score"] = float(scores.mean())
        group["score_ci95"] = _bootstrap(scores)
        group["metrics"] = {m: float(np.mean([r["metrics"][m] for r in ok])) for m in ok[0]["metrics"]}
        group["at_fault_collisions"] = sum(sum(c["at_fault"] for c in r["collisions"]) for r in ok)
        group["collisions"] = sum(len(r["collisions"]) for r in ok)
        group["mrm_events"] = sum(len(r["mrm"]) for r in ok)
        group["scenarios_with_mrm"] = sum(1 for r in ok if r["mrm"])
        group["mrm_s"] = float(sum(r["mrm_s"] for r in ok))
        states: dict[str, float] = {}
        for r in ok:
            for k, v in r["runtime_states_s"].items():
                states[k] = states.get(k, 0.0) + v
        group["runtime_states_s"] = {k: round(v, 1) for k, v in sorted(states.items())}
        by_situation: dict[str, list[float]] = {}
        for r in ok:
            by_situation.setdefault(r["situation"], []).append(r["score"])
        group["by_situation"] = {k: {"n": len(v), "score": float(np.mean(v))} for k, v in sorted(by_situation.items())}
        group["comfort_failed"] = _count(k for r in ok for k in r["details"]["comfort_failed"])
        group["receiver_errors"] = _sum_counts(r["receiver"]["errors"] for r in ok)
        group["late_world_steps"] = sum(r["late_steps"] or 0 for r in ok)  # None in lockstep: none can be
        group["lockstep_misses"] = sum(r.get("lockstep_misses") or 0 for r in ok)
        group["plan_check"] = _sum_counts(r["planner"].get("plan_check", {}) for r in ok)  # plans failing each check
    return out


def _count(items) -> dict[str, int]:
    out: dict[str, int] = {}
    for k in items:
        out[k] = out.get(k, 0) + 1
    return dict(sorted(out.items()))


def _sum_counts(counts) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in counts:
        for k, n in c.items():
            out[k] = out.get(k, 0) + n
    return dict(sorted(out.items()))


def _bootstrap(scores: np.ndarray, n: int = 2000, seed: int = 0) -> list[float]:
    rng = np.random.default_rng(seed)
    means = rng.choice(scores, (n, len(scores))).mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def plan_scenarios(args, logs: Path | None = None, map_fn: Callable = map) -> list[Scenario]:
    base = held_out(args.scenarios, args.seeds_from, duration_s=args.duration, logs=logs, map_fn=map_fn)
    out: list[Scenario] = []
    for mode in args.modes:
        reactive = mode == "R"
        for planner in args.planners:
            sets = [False, True] if planner == "runtime" and args.fd == "both" else [args.fd == "fd"]
            for fd in sets:
                out += [replace(s, planner=planner, reactive=reactive, fd=fd) for s in base]
    if args.sweep:
        sweep_base = base[:: max(1, len(base) // args.sweep)][: args.sweep]  # as many stop starts as approaches
        for planner in ("runtime", "expert"):
            for latency in SWEEP_LATENCIES_S:
                out += [replace(s, planner=planner, extra_latency_s=latency) for s in sweep_base]
            out += [replace(s, planner=planner, slow_actuator=True) for s in sweep_base]
    if args.faults:
        for fault in FAULTS:
            out += [replace(s, planner="runtime", fault=fault) for s in base[: args.faults]]
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tiwm-sim", description=__doc__.splitlines()[0])
    p.add_argument(
        "--model", type=Path, default=DEFAULT_BUNDLE, help=f"the runtime's bundle (default {DEFAULT_BUNDLE})"
    )
    p.add_argument("--scenarios", type=int, default=100, help="scenarios, one per seed from --seeds-from (default 100)")
    p.add_argument("--seeds-from", type=int, default=SEEDS_FROM, help=f"first scenario seed (default {SEEDS_FROM})")
    p.add_argument("--duration", type=float, default=20.0, help="scored seconds per scenario (default 20)")
    p.add_argument(
        "--planners",
        type=lambda v: v.split(","),
        default=list(PLANNERS),
        help=f"comma-separated, of {', '.join(PLANNERS)} (default all)",
    )
    p.add_argument("--modes", type=lambda v: v.split(","), default=["NR", "R"], help="NR (log replay), R (reactive)")
    p.add_argument("--fd", choices=("classic", "fd", "both"), default="classic", help="CAN set of the runtime")
    p.add_argument(
        "--sweep",
        type=int,
        default=0,
        metavar="N",
        help="the runtime and the expert at +50/+100/+200 ms and with a slow actuator, on N scenarios spread evenly",
    )
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="lockstep",
        help="lockstep (default): the world waits for each plan and runs on simulated time, so a run repeats; "
        "wall: real time, as on a vehicle (late steps measured)",
    )
    p.add_argument(
        "--latency-ms",
        type=float,
        default=0.0,
        help="lockstep: a scene's capture to the first control target from its plan (default 0, as nuPlan; "
        "the measured compute path is tiwm-bench's)",
    )
    p.add_argument("--faults", type=int, default=0, metavar="N", help="each fault scenario on the first N")
    p.add_argument("--workers", type=int, default=1, help="runtime scenarios at once (default 1: on 2 cores)")
    p.add_argument("--baseline-workers", type=int, default=4, help="baseline scenarios at once (default 4)")
    p.add_argument("--out", type=Path, default=Path("out/sim"), help="where each run and the summary go")
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the scenarios and record the expert logs as tasks on a Ray cluster: 'auto' or ray://HOST:PORT "
        "joins one, 'local' starts one here (the 'ray' extra; --out on storage every node sees)",
    )
    p.add_argument("--runtime-arg", action="append", default=[], help="passed to each tiwm-runtime")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the results already in --out of the same model and runtime arguments; run only the rest",
    )
    p.add_argument(
        "--compare",
        nargs=2,
        metavar=("RUN_A", "RUN_B"),
        help="no simulation: pair two runs' results scenario by scenario (a run directory, or DIR:CONFIGURATION "
        "such as 'out/sim:runtime classic NR') and say which is better, with a paired bootstrap interval",
    )
    p.add_argument("--quiet", action="store_true")
    return p


@boundary("tiwm-sim")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.compare:
        from .compare import compare_main

        return compare_main(*args.compare)
    if args.latency_ms < 0 or (args.latency_ms and args.clock == "wall"):
        raise TiwmError("--latency-ms is a lockstep run's declared latency: 0 or more, and not with --clock wall")
    bad = [pl for pl in args.planners if pl not in PLANNERS] + [m for m in args.modes if m not in ("NR", "R")]
    if bad:
        raise TiwmError(f"unknown planner or mode {bad}")
    if "runtime" in args.planners or args.sweep or args.faults:
        if not (args.model / "manifest.json").is_file():
            raise TiwmError(f"no bundle at {args.model} (tiwm-export --int8 --out {args.model})")
    why = netns.namespace_unavailable()
    if why:
        raise TiwmError(f"the closed loop needs a private network namespace: {why}")
    args.out.mkdir(parents=True, exist_ok=True)
    config_path = args.out / "config.json"
    earlier = json.loads(config_path.read_text()) if args.resume and config_path.is_file() else None
    if "runtime" in args.planners or args.sweep or args.faults:
        args.runtime_arg = pin_engine(args.model, args.runtime_arg, earlier)
    config = run_config(args)
    done: dict[str, dict] = {}
    if earlier is not None:
        if earlier != config:
            raise TiwmError(f"cannot resume {args.out}: it ran {earlier}, this is {config}")
        done = finished_runs(args.out)
    config_path.write_text(json.dumps(config, indent=1))
    t0 = time.monotonic()
    logs = args.out.resolve() / "logs"
    pool, map_fn = _engine(args.ray)
    scenarios = plan_scenarios(args, logs, map_fn)
    done = {s.name: done[s.name] for s in scenarios if done.get(s.name, {}).get("scenario") == s.to_dict()}
    kept = f", {len(done)} kept from the earlier run" if args.resume else ""
    runs = f"{len(scenarios)} runs of {args.scenarios} scenarios from seed {args.seeds_from}"
    print(f"tiwm-sim: {runs}{kept} -> {args.out}", flush=True)
    results = run_all(
        scenarios,
        args.model.resolve(),
        args.out.resolve(),
        args.workers,
        args.baseline_workers,
        tuple(args.runtime_arg),
        not args.quiet,
        logs=logs,
        done=done,
        clock=Clock(args.clock, args.latency_ms),
        executor=pool,
    )
    bases = {(s.seed, s.start, s.duration_s): s for s in scenarios if not s.fault}
    expert_log = {key: score_log(replace(s, planner="expert"), logs) for key, s in bases.items()}
    summary = {
        "configurations": summarize(results),
        "expert_log": _log_summary(expert_log),
        "scenarios": args.scenarios,
        "duration_s": args.duration,
        "wall_s": time.monotonic() - t0,
        "kept_from_earlier_run": len(done),
        "cpu": _cpu_flags(),
        "clock": {"kind": args.clock, "latency_ms": args.latency_ms},
    }
    (args.out / "results.json").write_text(json.dumps(results))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    for name, g in sorted(summary["configurations"].items()):
        if "score" in g:
            errors = f", {g['errors']} failed to run" if g["errors"] else ""
            print(
                f"tiwm-sim: {name:<32} CLS {g['score'] * 100:5.1f}  at-fault collisions {g['at_fault_collisions']:3d}  "
                f"MRMs {g['mrm_events']:3d}  ({g['scenarios']} scenarios{errors})",
                flush=True,
            )
    return 0 if all("error" not in r for r in results) else 1


def _engine(ray_address: str | None) -> tuple[Callable, Callable]:
    """The executor factory and the map for the candidates' logs: threads here, or Ray's tasks."""
    if ray_address is None:
        return (lambda n, cpus: threads(n)), map
    try:
        from . import cluster

        cluster.connect(ray_address)
    except ImportError:
        raise TiwmError("--ray needs Ray: pip install 'tiwm-edge[ray]'") from None
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise TiwmError(f"--ray {ray_address}: {exc}") from None
    return cluster.executor, cluster.map_tasks


def pin_engine(bundle: Path, runtime_args: list[str], earlier: dict | None) -> list[str]:
    """The runtime arguments with one engine for every scenario: a run compares scenarios, so `auto`,
    which may measure a different engine fastest in each runtime process, is settled once here (or
    taken from the run being resumed). An --engine the user gave stays."""
    if any(a == "--engine" or a.startswith("--engine=") for a in runtime_args):
        return runtime_args
    pinned = [a for a in (earlier or {}).get("runtime_args", []) if a.startswith("--engine=")]
    if pinned:
        return [*runtime_args, pinned[0]]
    from tiwm import engine as engines
    from tiwm.io.bundle.manifest import load_bundle

    b = load_bundle(bundle)
    feeds = {
        "encoder": {"bev": np.zeros((1, *b.spec.raster_shape), np.float32)},
        "planner": {"tokens": np.zeros((1, b.spec.history.frames, b.spec.tokens.count, b.spec.tokens.dim), np.float32)},
    }

    def tick_on(engine):
        sessions = {role: engines.session(b.path(role), engine) for role in feeds}
        return lambda: [sessions[role].run(None, feed) for role, feed in feeds.items()]

    chosen, _ = engines.fastest(engines.candidates(engines.EngineConfig()), tick_on)
    print(f"tiwm-sim: every runtime process runs on engine {chosen.describe()}", flush=True)
    return [*runtime_args, f"--engine={chosen.name}"]


def run_config(args) -> dict:
    """What a resumed run must share with the results it keeps (the scenarios are compared one by one)."""
    manifest = args.model / MANIFEST
    return {
        "model_manifest_sha256": sha256_file(manifest) if manifest.is_file() else None,
        "runtime_args": list(args.runtime_arg),
        "clock": args.clock,
        "latency_ms": args.latency_ms,
    }


def score_log(scenario: Scenario, logs: Path | None = None) -> dict:
    """The expert's own open-loop run, scored like any other: the world's rule driver, no vehicle model."""
    from .closed_loop import expert_track
    from .geometry import MapGeometry
    from .history import agents_of
    from .metrics import score_scenario

    log = ExpertLog.cached(scenario, logs)
    steps = np.arange(scenario.engage_step, scenario.steps, 2)
    ego = expert_track(log, steps, scenario)
    score = score_scenario(
        MapGeometry(log.world), ego, [agents_of(log.agents[k]) for k in steps], ego, log.world.paths[log.route_index]
    )
    return {"score": score.score, "metrics": score.metrics, "situation": log.situation(scenario)}


def _log_summary(scored: dict) -> dict:
    if not scored:
        return {}
    vals = list(scored.values())
    return {
        "scenarios": len(vals),
        "score": float(np.mean([v["score"] for v in vals])),
        "metrics": {m: float(np.mean([v["metrics"][m] for v in vals])) for m in vals[0]["metrics"]},
    }


def _cpu_flags() -> str:
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return ""
    keep = ("avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "amx_tile")
    return f"{os.cpu_count()} cores; " + " ".join(f for f in flags.split(":", 1)[1].split() if f in keep)


if __name__ == "__main__":
    sys.exit(main())
