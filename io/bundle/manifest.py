"""Model bundles: a directory of ONNX graphs plus manifest.json. Read and verified here.

Both export (which writes bundles) and the runtime (which serves them) use this module,
so the bundle format has one definition.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from tiwm.errors import TiwmError
from tiwm.io.bundle.spec import Spec, SpecError

BUNDLE_FORMAT = "tiwm-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# role -> (file name, input names, output names); the I/O contract of every bundle.
GRAPHS = {
    "encoder": ("encoder.onnx", ("bev",), ("tokens",)),
    "planner": ("planner.onnx", ("tokens",), ("trajectory",)),
    "full": ("full.onnx", ("bev_history",), ("trajectory",)),
}


class BundleError(TiwmError, ValueError):
    """A bundle that is missing, tampered with, or not servable; the message names the problem."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class Bundle:
    root: Path
    manifest: dict
    spec: Spec

    def path(self, role: str) -> Path:
        return self.root / GRAPHS[role][0]

    @property
    def short_hash(self) -> str:
        """First 8 hex digits of the sha256 over the manifest's file hashes (shown on CAN)."""
        joined = "".join(f"{n}:{f['sha256']}" for n, f in sorted(self.manifest["files"].items()))
        return hashlib.sha256(joined.encode()).hexdigest()[:8]

    @property
    def precision(self) -> str:
        return self.graph_precision("encoder")

    def graph_precision(self, role: str) -> str:
        """The precision the manifest records for a role's graph ("fp32", "int8", "bf16", ...)."""
        return self.manifest["files"][GRAPHS[role][0]]["precision"]


def write_manifest(root: Path, manifest: dict) -> Path:
    path = Path(root) / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path


def load_bundle(root: str | Path, roles: tuple[str, ...] = ("encoder", "planner"), verify: bool = True) -> Bundle:
    """Read manifest.json and check every listed file's sha256 (and that `roles` are present)."""
    root = Path(root)
    mpath = root / MANIFEST
    if not mpath.is_file():
        raise BundleError(f"{root} is not a model bundle: {MANIFEST} is missing")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{mpath} is not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{mpath}: format is not {BUNDLE_FORMAT!r}")
    if manifest.get("format_version") != BUNDLE_FORMAT_VERSION:
        raise BundleError(
            f"{mpath}: format_version {manifest.get('format_version')!r} is not "
            f"{BUNDLE_FORMAT_VERSION} (re-export the bundle with this tiwm-export)"
        )
    try:
        spec = Spec.from_dict(manifest.get("spec"))
    except SpecError as exc:
        raise BundleError(f"{mpath}: {exc}") from None
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise BundleError(f"{mpath}: 'files' is missing")
    for role in roles:
        name = GRAPHS[role][0]
        if name not in files:
            raise BundleError(f"{mpath}: the bundle has no {name} ({role} graph)")
    if verify:
        for name, entry in files.items():
            fpath = root / name
            if not fpath.is_file():
                raise BundleError(f"{root}: {name} is listed in the manifest but missing")
            digest = sha256_file(fpath)
            if digest != entry.get("sha256"):
                raise BundleError(
                    f"{root}: {name} sha256 {digest[:12]}… does not match the manifest's "
                    f"{str(entry.get('sha256'))[:12]}… (file modified or corrupted)"
                )
    return Bundle(root=root, manifest=manifest, spec=spec)
