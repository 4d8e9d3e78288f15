"""tiwm-train: train TIWM on synthetic scene sequences, rasterized exactly as the runtime does.

Efficiency on 2 CPU cores: a batch is a few consecutive-frame sequences; every frame is
encoded once and the 4-frame windows are built from the shared token tensor (consecutive
windows share 3 of their 4 frames). bf16 autocast where the CPU has AMX (or on a GPU).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from tiwm.errors import boundary
from tiwm.export.checkpoint import load_checkpoint, save_checkpoint, training_record
from tiwm.export.model import TIWM, ModelConfig, intent_alignment_loss, trajectory_loss
from tiwm.io.bundle.spec import DEFAULT_PRESET, PRESETS, preset
from tiwm.world.dataset import RasterSequences, synthetic_sequences

TRAIN_SEEDS_FROM = 0  # scene seeds [0, N) train; validation and evaluation use disjoint ranges
VAL_SEEDS_FROM = 1_000_000  # tiwm-eval uses 2_000_000.. (export/evaluate.py)
STOP_LINE_SEEDS_FROM = 5_000_000  # --stop-line-scenes (int8 calibration uses 3e6.. and 4e6..)
STOP_LINE_START_M = (15.0, 45.0)  # ego spawn distance before its stop line, 5 s before frame 0
RECOVERY_SEEDS_FROM = 8_000_000  # --recovery-scenes (the closed loop holds out 6e6..): pushed off the lane
SEQ_LEN = 16  # frames at the history stride per sequence (8 s at 2 Hz) -> 13 windows
RASTER_CHUNK = 32  # sequences rasterized in float32 at a time (22 MB each) before they become uint8


def cpu_has_amx() -> bool:
    try:
        return "amx_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def load_or_make(spec, seeds: list[int], length: int, cache: Path | None, desc: str, **world) -> RasterSequences:
    """Rasterized sequences, cached as uint8 (rasters are in [0, 1]) so reruns skip the simulator.

    Frames stay uint8 in memory (a quarter of float32; `as_float` converts a batch)."""
    from tiwm.io.host.progress import Progress

    if cache is not None:
        path = cache / f"{desc}-{spec.preset}-{seeds[0]}-{len(seeds)}x{length}.npz"
        if path.is_file():
            z = np.load(path)
            return RasterSequences(z["frames"], z["futures"], z["valid"], list(z["seeds"]))
    frames = np.empty((len(seeds), length, *spec.raster_shape), np.uint8)
    futures, valid = [], []
    with Progress(total=len(seeds), desc=f"rasterizing {desc} scenes") as bar:
        for lo in range(0, len(seeds), RASTER_CHUNK):
            part = synthetic_sequences(spec, seeds[lo : lo + RASTER_CHUNK], length, progress=bar.update, **world)
            frames[lo : lo + len(part.seeds)] = np.round(part.frames * 255)
            futures.append(part.futures)
            valid.append(part.valid)
    seqs = RasterSequences(frames, np.concatenate(futures), np.concatenate(valid), list(seeds))
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(path, frames=seqs.frames, futures=seqs.futures, valid=seqs.valid, seeds=np.array(seqs.seeds))
    return seqs


@dataclass(frozen=True)
class StepOptions:
    """How a training step runs; each measured on its own in tiwm.train.step_bench (docs/demo-model.md).
    None of them changes what is computed, only how fast: the losses agree within bf16's rounding."""

    channels_last: bool = True  # the model and its input in NHWC: oneDNN's convolutions want it
    fused_adamw: bool = True  # one fused AdamW kernel over all parameters instead of a loop of ops
    mirror_uint8: bool = True  # mirror the uint8 frames, then scale once in place (a quarter of the bytes)
    no_mmap: bool = True  # glibc keeps the large activations on its heap: no page faults each step

    @classmethod
    def baseline(cls) -> StepOptions:
        return cls(False, False, False, False)


M_MMAP_MAX = -4  # glibc mallopt(3)
GLIBC_MMAP_MAX_DEFAULT = 65536


def set_mmap(enabled: bool) -> None:
    """glibc's mmap threshold for large blocks (MALLOC_MMAP_MAX_, set from inside the process)."""
    import ctypes

    try:
        ctypes.CDLL(None).mallopt(M_MMAP_MAX, GLIBC_MMAP_MAX_DEFAULT if enabled else 0)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def as_float(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).float() / 255.0


def make_batch(data: RasterSequences, idx, frames: int, augment: bool, gen: torch.Generator, opts: StepOptions):
    """(bev [B, T, C, H, W] float in 0..1, future [B, W, P, 2], valid [B, W]) for sequences idx."""
    fut = torch.from_numpy(data.futures[idx, frames - 1 :])
    valid = torch.from_numpy(data.valid[idx, frames - 1 :])
    if opts.mirror_uint8:
        raw = torch.from_numpy(data.frames[idx])
        if augment:
            raw, fut = _augment_mirror(raw, fut, gen)
        bev = raw.float().div_(255.0)
    else:
        bev = as_float(data.frames[idx])
        if augment:
            bev, fut = _augment_mirror(bev, fut, gen)
    return bev, fut, valid


def _model_layout(model: TIWM, x: torch.Tensor) -> torch.Tensor:
    """x in the memory format the encoder's first convolution was put in."""
    conv = next(p for p in model.encoder.parameters() if p.dim() == 4)
    if conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous():
        return x.contiguous(memory_format=torch.channels_last)
    return x


def windows_forward(model: TIWM, bev: torch.Tensor, frames: int, return_all: bool = False):
    """bev [B, T, C, H, W] -> trajectories of every window [B, T-F+1, P, 2] (each frame encoded once)."""
    b, t = bev.shape[:2]
    x = _model_layout(model, bev.flatten(0, 1))
    tokens = model.encoder(x).view(b, t, model.spec.tokens.count, model.spec.tokens.dim)
    wins = torch.stack([tokens[:, k - frames + 1 : k + 1] for k in range(frames - 1, t)], dim=1)  # [B, W, F, N, D]
    out = model.planner.forward_all(wins.flatten(0, 1))
    traj = out["trajectory"].view(b, t - frames + 1, -1, 2)
    if return_all:
        return traj, out, tokens
    return traj


def ade_fde(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    d = np.linalg.norm(pred - gt, axis=-1)
    return float(d.mean()), float(d[..., -1].mean())


@torch.no_grad()
def evaluate_model(model: TIWM, seqs: RasterSequences, device, autocast: bool, batch: int = 2) -> dict:
    model.eval()
    f = model.spec.history.frames
    preds, gts = [], []
    for i in range(0, len(seqs.frames), batch):
        bev = as_float(seqs.frames[i : i + batch]).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            traj = windows_forward(model, bev, f).float().cpu().numpy()
        fut, val = seqs.futures[i : i + batch, f - 1 :], seqs.valid[i : i + batch, f - 1 :]
        preds.append(traj[val])
        gts.append(fut[val])
    pred, gt = np.concatenate(preds), np.concatenate(gts)
    ade, fde = ade_fde(pred, gt)
    return {"ade_m": ade, "fde_m": fde, "windows": int(len(pred))}


def _augment_mirror(bev: torch.Tensor, fut: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror left-right for half the sequences: flip raster columns, negate y of the future."""
    flip = torch.rand(bev.shape[0], generator=gen) < 0.5
    if flip.any():
        bev = bev.clone()
        fut = fut.clone()
        bev[flip] = bev[flip].flip(-1)
        fut[flip, ..., 1] = -fut[flip, ..., 1]
    return bev, fut


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tiwm-train", description="Train TIWM on synthetic scene sequences.")
    p.add_argument("--out", type=Path, default=Path("build/train"), help="run directory (checkpoints, log)")
    p.add_argument("--spec", choices=sorted(PRESETS), default=DEFAULT_PRESET)
    p.add_argument("--seed", type=int, default=0, help="seed for weights, batches and augmentation")
    p.add_argument("--train-scenes", type=int, default=400, help="training scene sequences (seeds 0..N-1)")
    p.add_argument("--val-scenes", type=int, default=24, help="validation sequences (disjoint seeds)")
    p.add_argument(
        "--stop-line-scenes",
        type=int,
        default=0,
        help="extra training sequences whose ego starts near its stop line (stop, wait, pull away)",
    )
    p.add_argument(
        "--recovery-scenes",
        type=int,
        default=0,
        help="extra training sequences whose ego is pushed off its lane centre and in speed, each frame of the "
        "drift labelled with its driver's return (world.recovery)",
    )
    p.add_argument(
        "--visited",
        type=Path,
        action="append",
        default=[],
        help="a tiwm-sim --out of the runtime's non-reactive runs on seeds from 9,000,000: the states it "
        "visited, each labelled with the world's rule driver from there (DAgger; train.visited); repeatable",
    )
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=2, help="sequences per step (each gives 13 windows)")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--warmup", type=int, default=0, help="linear learning-rate warm-up steps (then cosine)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--intent-loss", type=float, default=0.0, help="weight of the ablation intent-alignment loss")
    p.add_argument("--augment", action="store_true", help="mirror augmentation")
    p.add_argument("--bf16", choices=("auto", "on", "off"), default="auto", help="bf16 autocast (auto: AMX or GPU)")
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init", type=Path, help="start from a checkpoint's weights")
    p.add_argument(
        "--resume-from",
        type=Path,
        help="without OUT/last.pt, go on from this checkpoint's weights, step and curve (a campaign's committed "
        "fp16 checkpoint: train.campaign), with fresh optimizer moments ramped in over --warmup",
    )
    p.add_argument("--cache", type=Path, default=Path("build/cache"), help="rasterized dataset cache")
    p.add_argument("--ddp", type=int, default=1, help="data-parallel processes (torch.distributed, gloo/nccl)")
    p.add_argument("--threads", type=int, default=0, help="torch threads per process (0: cores / processes)")
    p.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this wall time")
    p.add_argument(
        "--checkpoint-minutes", type=float, default=10.0, help="also save OUT/last.pt this often (wall time)"
    )
    p.add_argument(
        "--no-speedups", action="store_true", help="the step as before the measured speed-ups (NCHW, unfused AdamW)"
    )
    return p


def _setup_ddp(rank: int, world: int) -> None:
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    os.environ.setdefault("MASTER_PORT", "29511")
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo", rank=rank, world_size=world)


def train_step(model: TIWM, opt, batch, autocast: bool, intent_weight: float = 0.0) -> torch.Tensor:
    """One optimizer step on (bev, future, valid); the loss before it."""
    bev, fut, valid = batch
    f = model.spec.history.frames
    model.train()
    with torch.autocast(bev.device.type, dtype=torch.bfloat16, enabled=autocast):
        traj, out, tokens = windows_forward(model, bev, f, return_all=True)
    loss = trajectory_loss(traj.float()[valid], fut[valid])
    if intent_weight > 0 and tokens.shape[1] > f:
        intent = out["intent"].view(traj.shape[0], traj.shape[1], *out["intent"].shape[1:])[:, :-1]
        loss = loss + intent_alignment_loss(intent.float(), tokens[:, f:].float().detach(), intent_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    return loss


def train(args, rank: int = 0, world: int = 1) -> dict:
    from tiwm.io.host.progress import Progress

    if world > 1:
        _setup_ddp(rank, world)
    torch.manual_seed(args.seed)
    threads = args.threads or max(1, (os.cpu_count() or 2) // world)
    torch.set_num_threads(threads)
    device = torch.device(f"cuda:{rank}" if torch.cuda.is_available() else "cpu")
    autocast = args.bf16 == "on" or (args.bf16 == "auto" and (device.type == "cuda" or cpu_has_amx()))
    spec = preset(args.spec)
    args.out.mkdir(parents=True, exist_ok=True)
    last = args.out / "last.pt"
    opts = StepOptions.baseline() if args.no_speedups else StepOptions()
    set_mmap(not opts.no_mmap)
    model = TIWM(spec, ModelConfig()).to(device)
    if opts.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # torch's stubs omit it
    opt = torch.optim.AdamW(
        model.parameters(), lr=args.lr, weight_decay=args.weight_decay, fused=opts.fused_adamw or None
    )
    step, history, args.init_training = 0, [], None
    if args.init:
        init_model, init_meta = load_checkpoint(args.init, spec)
        model.load_state_dict(init_model.state_dict())
        args.init_training = training_record(init_meta)  # the manifest keeps the whole recipe
    fresh_moments_at = 0  # the step the optimizer's moments started from nothing
    if args.resume and last.is_file():
        state = torch.load(last, map_location="cpu", weights_only=True)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["state_dict"].items()})
        opt.load_state_dict(state["meta"]["optimizer"])
        step, history = int(state["meta"]["step"]), list(state["meta"]["history"])
    elif args.resume_from:
        went_on, meta = load_checkpoint(args.resume_from, spec)
        model.load_state_dict(went_on.state_dict())
        step, history = int(meta.get("step", 0)), list(meta.get("history", []))
        args.init_training = (meta.get("training") or {}).get("init")
        fresh_moments_at = step
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    seeds = list(range(TRAIN_SEEDS_FROM, TRAIN_SEEDS_FROM + args.train_scenes))
    data = load_or_make(spec, seeds, SEQ_LEN, args.cache, "train")
    extras: list[tuple[int, int, str, dict]] = [
        (args.stop_line_scenes, STOP_LINE_SEEDS_FROM, "stopline", {"ego_before_stop_m": STOP_LINE_START_M}),
        (args.recovery_scenes, RECOVERY_SEEDS_FROM, "recovery", {"recovery": True}),
    ]
    for count, first, desc, world_args in extras:
        if not count:
            continue
        data = _joined(
            data, load_or_make(spec, list(range(first, first + count)), SEQ_LEN, args.cache, desc, **world_args)
        )
    for out in args.visited:
        from .visited import runs_in, visited_sequences

        runs = runs_in(out)
        with Progress(total=len(runs), desc=f"labelling the states visited in {out}") as bar:
            data = _joined(data, visited_sequences(spec, runs, SEQ_LEN, progress=bar.update))
    val = load_or_make(spec, list(range(VAL_SEEDS_FROM, VAL_SEEDS_FROM + args.val_scenes)), SEQ_LEN, args.cache, "val")
    f = spec.history.frames
    shard = np.arange(rank, len(data.frames), world)
    gen = torch.Generator().manual_seed(args.seed * 1000 + rank + step)
    rng = np.random.default_rng(args.seed * 1000 + rank + step)

    def sched(s: int) -> float:
        # A warm start re-enters with fresh AdamW moments: ramp up before the cosine decay.
        warm = min(1.0, (s - fresh_moments_at + 1) / args.warmup) if args.warmup else 1.0
        return warm * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps))

    started = saved = time.monotonic()
    t0 = started - 60 * (history[-1]["minutes"] if history else 0.0)  # minutes add up across resumes
    val_ade = float("nan")
    loss = torch.tensor(float("nan"))  # no step yet (a resume already at --steps)
    bar = Progress(total=args.steps, initial=step, desc="tiwm-train", enabled=rank == 0)
    while step < args.steps:
        idx = rng.choice(shard, size=args.batch, replace=False)
        batch = [t.to(device) for t in make_batch(data, idx, f, args.augment, gen, opts)]
        for g in opt.param_groups:
            g["lr"] = args.lr * sched(step)
        loss = train_step(model if world == 1 else net.module, opt, batch, autocast, args.intent_loss)  # type: ignore[arg-type]
        step += 1
        if rank == 0 and (step % args.val_every == 0 or step == args.steps):
            val_ade = evaluate_model(model, val, device, autocast)["ade_m"]
            history.append(
                {"step": step, "loss": loss.item(), "val_ade_m": val_ade, "minutes": (time.monotonic() - t0) / 60}
            )
            _save(last, model, opt, step, history, args, autocast)
            saved = time.monotonic()
        elif rank == 0 and (time.monotonic() - saved) / 60 >= args.checkpoint_minutes:
            _save(last, model, opt, step, history, args, autocast)  # a stretch cut short loses at most this much
            saved = time.monotonic()
        bar.set_postfix(loss=f"{loss.item():.3f}", val_ade=f"{val_ade:.2f}")
        bar.update(1)
        if args.max_minutes and (time.monotonic() - started) / 60 >= args.max_minutes:
            if rank == 0:
                _save(last, model, opt, step, history, args, autocast)
            break
    bar.close()
    result = {}
    if rank == 0:
        result = evaluate_model(model, val, device, autocast)
        result.update(step=step, minutes=(time.monotonic() - t0) / 60)
        if not history or history[-1]["step"] != step:  # a stretch cut by --max-minutes ends its curve here
            history.append(
                {"step": step, "loss": loss.item(), "val_ade_m": result["ade_m"], "minutes": result["minutes"]}
            )
        _save(last, model, opt, step, history, args, autocast)
        (args.out / "train_log.json").write_text(json.dumps({"history": history, "final_val": result}, indent=1))
    if world > 1:
        dist.destroy_process_group()
    return result


def _joined(data: RasterSequences, extra: RasterSequences) -> RasterSequences:
    """The training data with `extra`'s sequences after its own."""
    return RasterSequences(
        np.concatenate([data.frames, extra.frames]),
        np.concatenate([data.futures, extra.futures]),
        np.concatenate([data.valid, extra.valid]),
        data.seeds + extra.seeds,
    )


def _data_description(args) -> str:
    text = (
        f"synthetic scenes, seeds {TRAIN_SEEDS_FROM}..{TRAIN_SEEDS_FROM + args.train_scenes - 1}, "
        f"{SEQ_LEN} frames at 2 Hz each"
    )
    if args.stop_line_scenes:
        lo, hi = STOP_LINE_START_M
        text += (
            f"; and seeds {STOP_LINE_SEEDS_FROM}..{STOP_LINE_SEEDS_FROM + args.stop_line_scenes - 1} "
            f"with the ego spawned {lo:g}..{hi:g} m before its stop line"
        )
    if args.recovery_scenes:
        text += (
            f"; and seeds {RECOVERY_SEEDS_FROM}..{RECOVERY_SEEDS_FROM + args.recovery_scenes - 1} with the ego pushed "
            "off its lane centre and in speed, labelled with its driver's return"
        )
    for out in args.visited:
        text += f"; and the states the runtime visited in the closed-loop runs of {out}, labelled by the rule driver"
    return text


def _save(path: Path, model: TIWM, opt, step: int, history: list, args, autocast: bool) -> None:
    meta = {
        "step": step,
        "history": history,
        "optimizer": opt.state_dict(),
        "training": {
            "data": _data_description(args),
            "steps": step,
            "batch_sequences": args.batch,
            "lr": args.lr,
            "warmup": args.warmup,
            "seed": args.seed,
            "augment": args.augment,
            "intent_loss": args.intent_loss,
            "bf16": autocast,
            "processes": args.ddp,
            "init": args.init_training,
        },
    }
    tmp = path.with_suffix(".tmp")
    save_checkpoint(tmp, model, meta)
    tmp.replace(path)


def _ddp_worker(rank: int, world: int, args) -> None:
    train(args, rank, world)


@boundary("tiwm-train")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.ddp > 1:
        import torch.multiprocessing as mp

        os.environ["MASTER_PORT"] = str(29511 + os.getpid() % 500)
        mp.spawn(_ddp_worker, args=(args.ddp, args), nprocs=args.ddp, join=True)
        log = json.loads((args.out / "train_log.json").read_text())
        result = log["final_val"]
    else:
        result = train(args)
    print(
        f"tiwm-train: step {result['step']}, validation ADE {result['ade_m']:.3f} m, FDE {result['fde_m']:.3f} m "
        f"over {result['windows']} windows; checkpoint {args.out / 'last.pt'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
