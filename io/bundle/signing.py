"""Detached Ed25519 signatures for model bundles (optional; needs the `signing` extra).

The signature covers manifest.json byte for byte; the manifest lists every file's sha256, so
a valid signature plus load_bundle's hash check vouch for every graph. It lives next to the
manifest as manifest.json.sig (raw 64 bytes). Keys are PEM files (PKCS8 private,
SubjectPublicKeyInfo public), so OpenSSL can make and read them as well:
    openssl genpkey -algorithm ed25519 -out signing.key
    openssl pkey -in signing.key -pubout -out signing.pub

    tiwm-sign keygen --key signing.key          (also writes signing.pub)
    tiwm-sign sign --key signing.key build/tiwm-int8
    tiwm-sign verify --pubkey signing.pub build/tiwm-int8
    tiwm-runtime --trusted-key signing.pub ...  (refuses a bundle without a valid signature)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tiwm.errors import boundary
from tiwm.io.bundle.manifest import MANIFEST, BundleError

SIGNATURE = MANIFEST + ".sig"


def _crypto():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:
        raise BundleError(
            "bundle signatures need the 'cryptography' package: pip install 'tiwm-edge[signing]'"
        ) from None
    return serialization, ed25519, InvalidSignature


def generate_key(key_path: Path) -> Path:
    """Write a new private key (mode 0600) and its public key next to it (.pub); returns the latter."""
    serialization, ed25519, _ = _crypto()
    key = ed25519.Ed25519PrivateKey.generate()
    key_path = Path(key_path)
    key_path.touch(mode=0o600, exist_ok=False)
    key_path.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    pub = key_path.with_suffix(".pub")
    pub.write_bytes(
        key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    return pub


def _load(path: Path, private: bool):
    serialization, ed25519, _ = _crypto()
    try:
        data = Path(path).read_bytes()
        key = (
            serialization.load_pem_private_key(data, password=None)
            if private
            else serialization.load_pem_public_key(data)
        )
    except (OSError, ValueError, TypeError) as exc:
        raise BundleError(f"{path}: not a readable PEM {'private' if private else 'public'} key ({exc})") from None
    expected = ed25519.Ed25519PrivateKey if private else ed25519.Ed25519PublicKey
    if not isinstance(key, expected):
        raise BundleError(f"{path}: not an Ed25519 key")
    return key


def sign_bundle(root: Path, key_path: Path) -> Path:
    root = Path(root)
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise BundleError(f"{root} is not a model bundle: {MANIFEST} is missing")
    sig = root / SIGNATURE
    sig.write_bytes(_load(key_path, private=True).sign(manifest.read_bytes()))
    return sig


def verify_signature(root: Path, pubkey_path: Path) -> None:
    """Raise BundleError unless manifest.json carries a valid signature by the trusted key."""
    _, _, invalid = _crypto()
    root = Path(root)
    key = _load(pubkey_path, private=False)
    sig = root / SIGNATURE
    if not sig.is_file():
        raise BundleError(f"{root}: {SIGNATURE} is missing, and a trusted key is configured (unsigned bundle)")
    try:
        key.verify(sig.read_bytes(), (root / MANIFEST).read_bytes())
    except invalid:
        raise BundleError(
            f"{root}: the signature does not match {MANIFEST} under {pubkey_path} "
            "(manifest modified, or signed by another key)"
        ) from None
    except OSError as exc:
        raise BundleError(f"{root}: {exc}") from None


@boundary("tiwm-sign")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tiwm-sign", description="Sign model bundles and verify their signatures (Ed25519 over manifest.json)."
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keygen", help="make a private key and its .pub")
    k.add_argument("--key", type=Path, required=True)
    s = sub.add_parser("sign", help="write BUNDLE/manifest.json.sig")
    s.add_argument("--key", type=Path, required=True)
    s.add_argument("bundle", type=Path, nargs="+")
    v = sub.add_parser("verify", help="check hashes and the signature")
    v.add_argument("--pubkey", type=Path, required=True)
    v.add_argument("bundle", type=Path, nargs="+")
    args = p.parse_args(argv)
    from tiwm.io.bundle.manifest import load_bundle

    if args.cmd == "keygen":
        print(f"tiwm-sign: wrote {args.key} and {generate_key(args.key)}")
    elif args.cmd == "sign":
        for b in args.bundle:
            load_bundle(b)  # never vouch for files that do not match their manifest
            print(f"tiwm-sign: wrote {sign_bundle(b, args.key)}")
    else:
        for b in args.bundle:
            load_bundle(b)
            verify_signature(b, args.pubkey)
            print(f"tiwm-sign: {b}: hashes and signature valid")
    return 0


if __name__ == "__main__":
    sys.exit(main())
