"""tiwm-bench: where every millisecond of a tick goes on 2 cores, against what a user would
otherwise run, measured side by side in one run.

Variants (same recorded synthetic scene sequence, interleaved A B C ... per round), each with
the engine it ran on (tiwm.engine):
  torch-full            torch eager, re-encoding all 4 frames every tick (the paper's model as is)
  torch-ring            torch eager, encoding only the newest frame (token ring)
  cpu-fp32-full         ONNX Runtime CPU EP, fp32 full.onnx (4 frames every tick)
  cpu-{fp32,int8}-ring  ONNX Runtime CPU EP, encoder + planner with the ring
  openvino-{fp32,bf16,int8}-ring
                        ONNX Runtime with the OpenVINO EP plugin, with the ring; int8 is the product
  bare-openvino-{bf16,int8}-ring
                        OpenVINO's own compile_model on the same ONNX files: the peer a user would assemble
Then the real runtime process end to end (default engine, and the CPU EP), stage by stage,
scaling, the engines' start-up, and (optionally) a soak.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from tiwm.calibration.timing import interleaved, pinned
from tiwm.errors import TiwmError, boundary
from tiwm.io.bundle.spec import Spec
from tiwm.world.dataset import synthetic_sequences

from . import e2e
from .report import markdown, plots, soak_markdown

CORES = 2


def machine_info() -> dict:
    import onnxruntime

    flags, model = set(), platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    versions = {"python": platform.python_version(), "numpy": np.__version__, "onnxruntime": onnxruntime.__version__}
    for mod in ("torch", "openvino", "cv2", "zenoh", "can", "cantools", "msgspec"):
        try:
            m = __import__(mod)
            versions[mod] = getattr(m, "__version__", "installed")
        except ImportError:
            versions[mod] = None
    return {
        "cpu": model,
        "cores_used": sorted(os.sched_getaffinity(0)),
        "logical_cpus": os.cpu_count(),
        "flags": {f: f in flags for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_int8", "amx_bf16")},
        "versions": versions,
        "kernel": platform.release(),
    }


def _ort(path: Path, threads: int = CORES):
    """ONNX Runtime's CPU EP (the MatMul roofline and the encoders' efficiency)."""
    from tiwm import engine as engines

    return engines.session(path, engines.reference(threads))


def _ring_tick(encode_fn, plan_fn, cache: list, bev: np.ndarray):
    """One ring tick: encode only the newest frame, plan over the cached three plus it."""
    tokens = encode_fn(bev)
    cache.extend([tokens] * (4 - len(cache)) if len(cache) < 3 else [tokens])  # steady state from tick one
    del cache[:-4]
    return plan_fn(np.stack(cache))


PRODUCT = "openvino-int8-ring"  # what tiwm-runtime runs by default where the OpenVINO EP offers a device
NATIVE_PRODUCT = "openvino-native-int8-ring"  # the product's own path through OpenVINO's runtime (tiwm.engine)
BARE_INT8 = "bare-openvino-int8-ring"  # what a user could assemble from the same files


def build_variants(fp32: Path, int8: Path | None, frames: np.ndarray, notes: dict) -> tuple[dict, dict]:
    """Callables that each run one tick on the next frame of the recorded sequence, and for each
    variant the engine, precision and bundle it runs."""
    from tiwm import engine as engines
    from tiwm.io.bundle.manifest import load_bundle

    variants: dict = {}
    info: dict = {}
    cursor = {"i": 0}

    def next_frame():
        cursor["i"] = (cursor["i"] + 1) % (len(frames) - 4)
        return cursor["i"] + 3

    try:
        import torch

        from tiwm.export.model import TIWM, ModelConfig

        torch.set_num_threads(CORES)
        manifest = json.loads((fp32 / "manifest.json").read_text())
        # the same architecture as the bundle (latency does not depend on the weights' values)
        model = TIWM(Spec.from_dict(manifest["spec"]), ModelConfig.from_dict(manifest["model"]["config"])).eval()
        tframes = torch.from_numpy(frames)
        tcache: list = []

        def torch_full():
            k = next_frame()
            with torch.inference_mode():
                return model(tframes[k - 3 : k + 1][None])

        def torch_ring():
            k = next_frame()
            with torch.inference_mode():
                tokens = model.encoder(tframes[k : k + 1])[0]
                tcache.extend([tokens] * (4 - len(tcache)) if len(tcache) < 3 else [tokens])
                del tcache[:-4]
                return model.planner(torch.stack(tcache)[None])

        variants["torch-full"], variants["torch-ring"] = torch_full, torch_ring
        info["torch-full"] = info["torch-ring"] = {"engine": f"torch {torch.__version__} eager", "precision": "fp32"}
    except ImportError:
        notes["torch"] = "torch is not installed (pip install '.[export]'): torch variants skipped"
    cpu = engines.reference(CORES)
    full = engines.session(fp32 / "full.onnx", cpu)

    def cpu_full():
        k = next_frame()
        return full.run(None, {"bev_history": frames[k - 3 : k + 1][None]})

    variants["cpu-fp32-full"] = cpu_full
    info["cpu-fp32-full"] = {"engine": cpu.describe(), "precision": "fp32", "bundle": str(fp32)}
    runs = [("cpu-fp32-ring", fp32, cpu), ("cpu-int8-ring", int8, cpu)]
    ov = engines.openvino_device()
    if ov[0] is not None:
        f32 = engines.resolve(engines.EngineConfig(engine="openvino", threads=CORES))
        bf16 = engines.resolve(engines.EngineConfig(engine="openvino", precision="bf16", threads=CORES))
        runs += [("openvino-fp32-ring", fp32, f32), ("openvino-bf16-ring", fp32, bf16), (PRODUCT, int8, f32)]
    else:
        notes["openvino"] = f"the OpenVINO EP is not available here ({ov[1]}): its variants are absent"
        if engines.openvino_native()[0] is not None:
            runs.append((NATIVE_PRODUCT, int8, engines.resolve(engines.EngineConfig(engine="openvino-native"))))
    for name, bundle, engine in runs:
        if bundle is None:
            continue
        planner = load_bundle(bundle, verify=False).graph_precision("planner")
        enc = engines.session(bundle / "encoder.onnx", engine)
        plan = engines.session(bundle / "planner.onnx", engines.for_graph(engine, planner))  # as the runtime does
        cache: list = []
        variants[name] = lambda enc=enc, plan=plan, cache=cache: _ring_tick(
            lambda b: enc.run(None, {"bev": b[None]})[0][0],
            lambda t: plan.run(None, {"tokens": t[None]}),
            cache,
            frames[next_frame()],
        )
        info[name] = {
            "engine": engine.describe(),
            "precision": "bf16" if "bf16" in name else ("int8" if bundle == int8 else "fp32"),
            "bundle": str(bundle),
        }
    try:
        import openvino as ov_bare

        core = ov_bare.Core()
        for name, bundle, hint in (("bare-openvino-bf16-ring", fp32, "bf16"), ("bare-openvino-int8-ring", int8, "f32")):
            if bundle is None:
                continue
            cfg = {
                "INFERENCE_NUM_THREADS": str(CORES),
                "PERFORMANCE_HINT": "LATENCY",
                "NUM_STREAMS": "1",
                "INFERENCE_PRECISION_HINT": hint,
            }
            ce = core.compile_model(str(bundle / "encoder.onnx"), "CPU", cfg)
            cp = core.compile_model(str(bundle / "planner.onnx"), "CPU", cfg)
            cache = []
            variants[name] = lambda ce=ce, cp=cp, cache=cache: _ring_tick(
                lambda b: ce([b[None]])[0][0], lambda t: cp([t[None]])[0], cache, frames[next_frame()]
            )
            info[name] = {
                "engine": f"OpenVINO {ov_bare.__version__} compile_model, hint {hint}",
                "precision": "bf16" if hint == "bf16" else "int8",
                "bundle": str(bundle),
            }
    except ImportError:
        notes["bare_openvino"] = "the openvino package is not installed (x86-64 Linux only): the peer is absent"
    except Exception as exc:  # a model OpenVINO cannot compile is reported, not fatal
        notes["bare_openvino"] = f"OpenVINO could not run these graphs: {type(exc).__name__}: {exc}"
    return variants, info


def cadenced(fn, period_s: float, reps: int) -> list[float]:
    """Milliseconds per call of fn called once every period_s, as the runtime calls its engine:
    a tick after the cores sat idle costs more than one right after another (docs/benchmark.md)."""
    out = []
    next_t = time.perf_counter()
    for _ in range(reps):
        next_t += period_s
        time.sleep(max(0.0, next_t - time.perf_counter()))
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def engine_startup(bundle: Path) -> dict:
    """Seconds to build the product's sessions with a cold and a warm compile cache, and the first tick."""
    import shutil
    import tempfile

    from tiwm import engine as engines
    from tiwm.io.bundle.manifest import load_bundle

    if engines.openvino_device()[0] is None:
        return {}
    b = load_bundle(bundle)
    cache = Path(tempfile.mkdtemp(prefix="tiwm-bench-cache-"))
    out = {}
    try:
        engine = engines.resolve(engines.EngineConfig(engine="openvino", threads=CORES, cache_dir=cache))
        bev = np.zeros((1, *b.spec.raster_shape), np.float32)
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            enc = engines.session(b.path("encoder"), engine, f"{b.short_hash}/encoder")
            plan = engines.session(b.path("planner"), engine, f"{b.short_hash}/planner")
            built = time.perf_counter() - t0
            enc.run(None, {"bev": bev})
            plan.run(
                None,
                {"tokens": np.zeros((1, b.spec.history.frames, b.spec.tokens.count, b.spec.tokens.dim), np.float32)},
            )
            out[label] = {"sessions_s": built, "first_tick_s": time.perf_counter() - t0 - built}
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    return out


def raster_benchmark(spec: Spec, reps: int) -> dict:
    """Rasterizing on one core: 64 agents, ~300 map polygons, the route (the issue's target case)."""
    from tiwm.io.scene.raster import Rasterizer
    from tiwm.world.synthetic import generate

    world, samples = generate(seed=5, count=8, rate_hz=2, vehicles=48, pedestrians=16, map_polygons=300)
    rz = Rasterizer(spec)
    t0 = time.perf_counter()
    rz.set_map(world.to_message())
    map_ms = (time.perf_counter() - t0) * 1e3
    scenes = [s.scene for s in samples]
    with pinned(1) as core:
        t = interleaved({"raster": lambda: rz.rasterize(scenes[int(time.perf_counter_ns()) % len(scenes)])}, reps)
    return {
        "core": core,
        "agents": len(scenes[0].agents),
        "map_polygons": len(world.features),
        "map_draw_once_ms": map_ms,
        **e2e.percentiles(t["raster"]),
    }


def gemm_roofline(reps: int = 20) -> dict:
    """MAC/s of a large int8 (U8S8) and fp32 MatMul that ONNX Runtime runs on the same cores."""
    import onnx
    from onnx import TensorProto, helper

    m = k = n = 1024
    rng = np.random.default_rng(0)
    out = {}
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    # int8: MatMulInteger U8 x S8 -> int32, the op MLAS runs on VNNI/AMX
    g = helper.make_graph(
        [helper.make_node("MatMulInteger", ["a", "b"], ["y"])],
        "mm8",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, [m, k])],
        [helper.make_tensor_value_info("y", TensorProto.INT32, [m, n])],
        [
            helper.make_tensor(
                "b", TensorProto.INT8, [k, n], rng.integers(-100, 100, (k, n)).astype(np.int8).tobytes(), raw=True
            )
        ],
    )
    p8 = tmp / "tiwm-gemm-int8.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(p8))
    g = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["y"])],
        "mm32",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])],
        [
            helper.make_tensor(
                "b", TensorProto.FLOAT, [k, n], rng.standard_normal((k, n)).astype(np.float32).tobytes(), raw=True
            )
        ],
    )
    p32 = tmp / "tiwm-gemm-fp32.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(p32))
    s8, s32 = _ort(p8), _ort(p32)
    a8 = rng.integers(0, 255, (m, k)).astype(np.uint8)
    a32 = rng.standard_normal((m, k)).astype(np.float32)
    t = interleaved({"int8": lambda: s8.run(None, {"a": a8}), "fp32": lambda: s32.run(None, {"a": a32})}, reps)
    for name in ("int8", "fp32"):
        out[f"{name}_matmul_gmacs"] = m * n * k / (np.median(t[name]) / 1e3) / 1e9
    return out


def encoder_macs(fp32_encoder: Path) -> int:
    """Multiply-accumulates of one frame through the encoder (Conv, MatMul, Gemm), from the graph."""
    import onnx
    from onnx import numpy_helper, shape_inference

    model = onnx.load(str(fp32_encoder))
    for inp in model.graph.input:  # batch 1
        inp.type.tensor_type.shape.dim[0].dim_value = 1
    model = shape_inference.infer_shapes(model)
    shapes = {
        v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output)
    }
    inits = {t.name: numpy_helper.to_array(t).shape for t in model.graph.initializer}
    total = 0
    for node in model.graph.node:
        if node.op_type == "Conv":
            w = inits[node.input[1]]
            out = shapes.get(node.output[0])
            if out:
                total += int(np.prod(out)) * int(np.prod(w[1:]))
        elif node.op_type in ("MatMul", "Gemm"):
            a = shapes.get(node.input[0]) or list(inits.get(node.input[0], ()))
            b = shapes.get(node.input[1]) or list(inits.get(node.input[1], ()))
            if a and b:
                total += int(np.prod(a)) * int(b[-1])
    return total


def _summary(times: list[float]) -> dict:
    return e2e.percentiles(times)


def run_suite(args) -> int:
    from tiwm.io.host.progress import Progress

    quick = args.quick
    rounds = args.rounds or (10 if quick else 300)
    seconds = args.seconds or (5.0 if quick else 30.0)
    main_seconds = args.main_seconds or (5.0 if quick else 300.0)  # 3,000 plans: p99 on 30 samples
    args.out.mkdir(parents=True, exist_ok=True)
    for needed in (args.fp32, args.int8):
        if not (needed / "manifest.json").is_file():
            raise TiwmError(f"no bundle at {needed}; run tiwm-export --int8 --out {args.int8} first")
    if args.soak_only:
        return run_soak(args)
    result: dict = {"quick": quick, "budget_ms": args.budget_ms, "notes": {}}
    with pinned(CORES) as cores:
        result["machine"] = machine_info()
        result["machine"]["cores_used"] = cores
        spec = Spec.from_dict(json.loads((args.fp32 / "manifest.json").read_text())["spec"])
        # the recorded sequence: one synthetic scene stream at 2 Hz, rasterized once
        seq = synthetic_sequences(spec, [77], 12 if quick else 24, vehicles=48, pedestrians=16)
        frames = seq.frames[0]
        variants, info = build_variants(args.fp32, args.int8, frames, result["notes"])
        with Progress(total=rounds, desc="variants (interleaved)") as bar:
            times = interleaved(variants, rounds, warmup=3 if quick else 10, progress=bar.update)
        result["variants"] = {name: {**_summary(t), **info[name]} for name, t in times.items()}
        result["product"] = _product(result["variants"])
        base = result["variants"].get("torch-full", {}).get("p50")
        for v in result["variants"].values():
            v["speedup_vs_torch_full_p50"] = base / v["p50"] if base else None
        result["variant_samples_ms"] = {k: [round(x, 3) for x in v] for k, v in times.items()}
        product = variants[result["product"]]
        # the goals' ticks, out of the crowd: among every variant, each runs after others that pushed
        # its weights out of the caches. The product alone back to back is the compute path's tick;
        # bare OpenVINO is met head to head, the two alone, interleaved
        result["product_alone"] = _summary(interleaved({"product": product}, rounds)["product"])
        if BARE_INT8 in variants:
            pair = interleaved({result["product"]: product, BARE_INT8: variants[BARE_INT8]}, rounds)
            result["head_to_head"] = {k: _summary(t) for k, t in pair.items()}
        # the product alone at the runtime's own cadence, 10 Hz: the cost of idle cores between ticks
        result["product_at_10hz"] = _summary(cadenced(product, 0.1, 20 if quick else 150))
        macs = encoder_macs(args.fp32 / "encoder.onnx")
        roof = gemm_roofline(10 if quick else 40)
        encoders = _encoder_sessions(args)
        bev = frames[:1]
        et = interleaved({k: partial(s.run, None, {"bev": bev}) for k, s in encoders.items()}, 20 if quick else 100)
        # the encoder's floor on these cores: its MACs at the measured MatMul peak of its precision
        floor = {p: macs / (roof[f"{p}_matmul_gmacs"] * 1e9) * 1e3 for p in ("int8", "fp32")}
        eff = {"encoder_gmac_per_frame": macs / 1e9, **roof, **{f"encoder_floor_{p}_ms": floor[p] for p in floor}}
        eff["encoders"] = {}
        for k, t in et.items():
            p50 = float(np.median(t))
            gmacs = macs / (p50 / 1e3) / 1e9
            precision = "fp32" if "fp32" in k else "int8"
            eff["encoders"][k] = {
                "p50_ms": p50,
                "gmacs": gmacs,
                "efficiency": gmacs / roof[f"{precision}_matmul_gmacs"],
                "vs_floor": p50 / floor[precision],
            }
        result["efficiency"] = eff
        result["startup"] = engine_startup(args.int8)
        result["raster"] = raster_benchmark(spec, 50 if quick else 500)
    why = e2e.namespace_unavailable()
    if why:
        result["notes"]["end_to_end"] = f"skipped: {why}"
    else:
        engine_args = ("--engine", args.engine)
        runs = [
            ("main", dict(rate_hz=10.0, seconds=main_seconds, agents=64, map_polygons=300, runtime_args=engine_args))
        ]
        if not quick:  # the FD set; with real-time scheduling; the CPU EP with and without spinning; as deployed
            runs += [
                (
                    "main-fd",
                    dict(
                        rate_hz=10.0,
                        seconds=main_seconds,
                        agents=64,
                        map_polygons=300,
                        runtime_args=(*engine_args, "--fd"),
                    ),
                )
            ]
            runs += [
                (
                    "main-realtime",
                    dict(
                        rate_hz=10.0,
                        seconds=seconds,
                        agents=64,
                        map_polygons=300,
                        runtime_args=(*engine_args, "--realtime", "50"),
                    ),
                )
            ]
            runs += [
                (
                    "main-cpu",
                    dict(rate_hz=10.0, seconds=seconds, agents=64, map_polygons=300, runtime_args=("--engine", "cpu")),
                )
            ]
            runs += [
                (
                    "main-cpu-spin",
                    dict(
                        rate_hz=10.0,
                        seconds=seconds,
                        agents=64,
                        map_polygons=300,
                        runtime_args=("--engine", "cpu", "--spin"),
                    ),
                )
            ]
            runs += [
                (
                    "main-viewer",
                    dict(
                        rate_hz=10.0,
                        seconds=seconds,
                        agents=64,
                        map_polygons=300,
                        runtime_args=engine_args,
                        viewer=True,
                    ),
                )
            ]
            runs += [
                (f"agents-{a}", dict(rate_hz=10.0, seconds=seconds / 2, agents=a, map_polygons=300))
                for a in (0, 16, 256)
            ]
            runs += [
                (f"map-{m}", dict(rate_hz=10.0, seconds=seconds / 2, agents=64, map_polygons=m)) for m in (50, 1000)
            ]
            runs += [
                (f"rate-{r:g}", dict(rate_hz=r, seconds=max(seconds / 2, 8 / r * 4), agents=64, map_polygons=300))
                for r in (2.0, 20.0)
            ]
            runs += [
                (
                    "can-outage",
                    dict(
                        rate_hz=10.0,
                        seconds=seconds,
                        agents=64,
                        map_polygons=300,
                        can_outage_s=(seconds / 3, 2 * seconds / 3),
                    ),
                )
            ]
            for _, kw in runs[5:]:
                kw.setdefault("runtime_args", engine_args)
        if args.soak:
            runs.append(
                (
                    "soak",
                    dict(rate_hz=10.0, seconds=args.soak * 60, agents=64, map_polygons=300, runtime_args=engine_args),
                )
            )
        result["end_to_end"] = {}
        for name, kw in Progress(runs, desc="end to end (runtime process)"):
            result["end_to_end"][name] = e2e.run_isolated(
                args.out / f"e2e-{name}.json",
                timeout=kw["seconds"] + 300,
                bundle=args.int8.resolve(),
                budget_ms=args.budget_ms,
                **kw,
            )
        main_run = result["end_to_end"]["main"]
        scaling: dict[str, dict] = {"agents": {}, "map_polygons": {}, "rate_hz": {}}
        for name, r in result["end_to_end"].items():
            if name in ("main-fd", "main-realtime", "main-cpu", "main-cpu-spin", "main-viewer", "can-outage"):
                continue
            if name == "main":
                scaling["agents"][64] = scaling["map_polygons"][300] = scaling["rate_hz"][10.0] = r["end_to_end_ms"]
            elif name.startswith("agents-"):
                scaling["agents"][r["agents"]] = r["end_to_end_ms"]
            elif name.startswith("map-"):
                scaling["map_polygons"][r["map_polygons"]] = r["end_to_end_ms"]
            elif name.startswith("rate-"):
                scaling["rate_hz"][r["rate_hz"]] = r["end_to_end_ms"]
        result["scaling"] = {k: dict(sorted(v.items())) for k, v in scaling.items()}
        result["goals"] = goals(result, main_run)
    (args.out / "bench.json").write_text(json.dumps(result, indent=1, default=str))
    md = markdown(result)
    (args.out / "bench.md").write_text(md)
    pngs = plots(result, args.out)
    print(md)
    print(f"tiwm-bench: wrote {args.out / 'bench.json'}, {args.out / 'bench.md'} and {', '.join(p.name for p in pngs)}")
    return 0


def run_soak(args) -> int:
    """Only the soak (the hour run by hand): the runtime process at 10 Hz for --soak minutes."""
    why = e2e.namespace_unavailable()
    if why:
        raise TiwmError(f"the soak needs a private network namespace: {why}")
    if args.soak <= 0:
        raise TiwmError("--soak-only needs --soak MIN")
    seconds = args.soak * 60
    print(f"tiwm-bench: soaking the runtime process for {args.soak:g} min at 10 Hz ...", flush=True)
    soak = e2e.run_isolated(
        args.out / "e2e-soak.json",
        timeout=seconds + 600,
        bundle=args.int8.resolve(),
        budget_ms=args.budget_ms,
        rate_hz=10.0,
        seconds=seconds,
        agents=64,
        map_polygons=300,
    )
    soak.pop("e2e_samples_ms", None)
    (args.out / "soak.json").write_text(json.dumps(soak, indent=1, default=str))
    md = "\n".join(["### tiwm-bench --soak-only", *soak_markdown(soak)]) + "\n"
    (args.out / "soak.md").write_text(md)
    print(md)
    print(f"tiwm-bench: wrote {args.out / 'soak.json'} and {args.out / 'soak.md'}")
    return 0


GOALS = {
    # the compute path, Zenoh put to the last frame handed to the CAN driver (a real bus adds its bus
    # time, reported beside it; end to end through udp_multicast stays a figure, not a goal)
    "compute_path_p50_ms": ("<=", 6.0),
    "compute_path_p99_ms": ("<=", 9.0),
    # the path around the engine: the compute path against the bundle's tick alone, in the same run
    "compute_path_vs_tick_p50": ("<=", 1.2),
    "compute_path_vs_tick_p99": ("<=", 1.5),
    "speedup_vs_torch_full_p50": (">=", 20.0),
    "tick_vs_bare_openvino_p50": ("<=", 0.85),  # the product's tick against bare OpenVINO on the same files
    "in_loop_inference_vs_alone_p50": ("<=", 1.1),
    "encoder_share_of_int8_matmul": (">=", 0.40),
}


def goals(result: dict, main_run: dict) -> dict:
    """Each goal with its measured value, met or MISSED, and the distance to it."""
    product = result["variants"][result["product"]]
    stages = main_run["stages_ms"]
    in_loop = (stages["encode"].get("p50", 0) + stages["plan"].get("p50", 0)) if stages["encode"].get("n") else None
    alone = result.get("product_alone") or product
    pair = result.get("head_to_head")
    values = {
        "compute_path_p50_ms": main_run.get("compute_path_ms", {}).get("p50"),
        "compute_path_p99_ms": main_run.get("compute_path_ms", {}).get("p99"),
        **{
            f"compute_path_vs_tick_{q}": main_run["compute_path_ms"][q] / alone[q]
            if main_run.get("compute_path_ms", {}).get(q) and alone.get(q)
            else None
            for q in ("p50", "p99")
        },
        "tick_vs_bare_openvino_p50": pair[result["product"]]["p50"] / pair[BARE_INT8]["p50"] if pair else None,
        "speedup_vs_torch_full_p50": product.get("speedup_vs_torch_full_p50"),
        "in_loop_inference_vs_alone_p50": in_loop / alone["p50"] if in_loop else None,
        "encoder_share_of_int8_matmul": result["efficiency"]["encoders"].get(result["product"], {}).get("efficiency"),
    }
    out = {}
    for name, (op, target) in GOALS.items():
        v = values[name]
        met = v is not None and (v <= target if op == "<=" else v >= target)
        out[name] = {
            "target": f"{op} {target:g}",
            "value": v,
            "met": met,
            "distance": None if v is None or met else abs(v - target),
        }
    # the loop's own share: against the engine alone at the same 10 Hz cadence, idle cores and all
    cadence = result["product_at_10hz"].get("p50")
    out["in_loop_inference_vs_alone_p50"].update(
        in_loop_p50_ms=in_loop,
        alone_p50_ms=alone["p50"],
        alone_at_10hz_p50_ms=cadence,
        vs_alone_at_10hz=in_loop / cadence if in_loop and cadence else None,
    )
    return out


def _product(variants: dict) -> str:
    """The variant tiwm-runtime's engine auto runs here: the OpenVINO EP where it offers a device,
    else the faster of the CPU EP and OpenVINO's own runtime, as auto measures them at start."""
    if PRODUCT in variants:
        return PRODUCT
    return min((v for v in ("cpu-int8-ring", NATIVE_PRODUCT) if v in variants), key=lambda v: variants[v]["p50"])


def _encoder_sessions(args) -> dict:
    """The encoders whose MAC/s the efficiency table reports, by variant name."""
    from tiwm import engine as engines

    cpu = engines.reference(CORES)
    out = {
        "cpu-fp32-ring": engines.session(args.fp32 / "encoder.onnx", cpu),
        "cpu-int8-ring": engines.session(args.int8 / "encoder.onnx", cpu),
    }
    if engines.openvino_device()[0] is not None:
        ov = engines.resolve(engines.EngineConfig(engine="openvino", threads=CORES))
        out[PRODUCT] = engines.session(args.int8 / "encoder.onnx", ov)
    elif engines.openvino_native()[0] is not None:
        native = engines.resolve(engines.EngineConfig(engine="openvino-native", threads=CORES))
        out[NATIVE_PRODUCT] = engines.session(args.int8 / "encoder.onnx", native)
    return out


@boundary("tiwm-bench")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-bench",
        description="Latency benchmark on 2 cores: variants side by "
        "side, the runtime end to end by stage, efficiency, scaling, soak.",
    )
    p.add_argument("--fp32", type=Path, default=Path("build/tiwm-int8/fp32"), help="fp32 bundle")
    p.add_argument("--int8", type=Path, default=Path("build/tiwm-int8"), help="int8 bundle")
    p.add_argument("--out", type=Path, default=Path("build/bench"), help="output folder (JSON, Markdown, PNG)")
    p.add_argument("--quick", action="store_true", help="a smoke run in well under 90 s")
    p.add_argument("--rounds", type=int, default=None, help="interleaved rounds per variant")
    p.add_argument("--seconds", type=float, default=None, help="end-to-end run length at 10 Hz (s)")
    p.add_argument(
        "--main-seconds", type=float, default=None, help="the main runs' length, classic and FD (default 300 s)"
    )
    p.add_argument("--soak", type=float, default=0.0, metavar="MIN", help="also soak N minutes at 10 Hz")
    p.add_argument("--soak-only", action="store_true", help="run only the soak (the hour run: --soak 60 --soak-only)")
    p.add_argument(
        "--budget-ms", type=float, default=None, help="deadline for the runtime's ticks (default: tiwm-runtime's)"
    )
    p.add_argument(
        "--engine",
        choices=("auto", "openvino", "cpu"),
        default="auto",
        help="the engine of the end-to-end runs (the variants table measures every engine)",
    )
    return run_suite(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
