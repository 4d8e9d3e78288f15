"""Checkpoints: a torch file holding the state dict, the spec and the model config.

Loaded with weights_only=True: a checkpoint can carry tensors and plain data, never code.
"""

from __future__ import annotations

from pathlib import Path

import torch

from tiwm.errors import TiwmError
from tiwm.io.bundle.spec import Spec, SpecError

from .model import TIWM, ModelConfig

CHECKPOINT_FORMAT = "tiwm-checkpoint/1"


class CheckpointError(TiwmError, ValueError):
    """A checkpoint that cannot be read or does not fit the model; the message says what differs."""


def training_record(meta: dict) -> dict:
    """A checkpoint's training recipe with its minutes and validation curve, taken from its history
    where it has one; an embedded checkpoint has none, and its record already holds both."""
    record = dict(meta.get("training") or {})
    history = meta.get("history", [])
    if history:
        record["minutes"] = round(history[-1]["minutes"], 1)
        record["validation_ade_m_by_step"] = {h["step"]: round(h["val_ade_m"], 3) for h in history}
    record.setdefault("minutes", None)
    record.setdefault("validation_ade_m_by_step", {})
    return record


def save_checkpoint(path: str | Path, model: TIWM, meta: dict | None = None, dtype: torch.dtype | None = None) -> None:
    state = {
        k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v).detach().cpu()
        for k, v in model.state_dict().items()
    }
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "spec": model.spec.to_dict(),
            "model_config": model.cfg.to_dict(),
            "state_dict": state,
            "meta": meta or {},
        },
        path,
    )


def _describe_mismatch(expected: dict, got: dict, limit: int = 8) -> str:
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(got[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in got and tuple(got[k].shape) != tuple(expected[k].shape)
    ]
    parts = []
    for label, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes)):
        if items:
            more = f" (+{len(items) - limit} more)" if len(items) > limit else ""
            parts.append(f"{label} ({len(items)}): " + ", ".join(items[:limit]) + more)
    return "; ".join(parts)


def load_checkpoint(path: str | Path, spec: Spec | None = None) -> tuple[TIWM, dict]:
    """Build a TIWM from a checkpoint. `spec`, when given, must equal the checkpoint's."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt or unsafe file
        raise CheckpointError(
            f"checkpoint {path} cannot be read safely (weights_only=True): "
            f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} is not a {CHECKPOINT_FORMAT} file "
            f"(format={blob.get('format') if isinstance(blob, dict) else type(blob).__name__})"
        )
    try:
        ck_spec = Spec.from_dict(blob["spec"])
        cfg = ModelConfig.from_dict(blob.get("model_config", {}))
    except (SpecError, TypeError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path}: {exc}") from None
    if spec is not None and spec != ck_spec:
        raise CheckpointError(
            f"checkpoint {path} was trained for spec preset {ck_spec.preset!r}, "
            f"which differs from the requested {spec.preset!r}"
        )
    model = TIWM(ck_spec, cfg)
    expected, got = model.state_dict(), blob.get("state_dict")
    if not isinstance(got, dict):
        raise CheckpointError(f"checkpoint {path} has no state_dict")
    mismatch = _describe_mismatch(expected, got)
    if mismatch:
        raise CheckpointError(f"checkpoint {path} does not fit TIWM: {mismatch}")
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in got.items()})
    return model.eval(), dict(blob.get("meta", {}))
