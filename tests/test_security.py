"""Security: mutual TLS and access control on the Zenoh link, with the ready configs in deploy/zenoh."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

pytest.importorskip("cryptography")

from certs import make_ca, make_leaf  # noqa: E402
from helpers import finish, free_port, spawn, stop, wait_for  # noqa: E402

from tiwm.io.zenoh.transport import TransportError, make_config, open_session  # noqa: E402

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


@pytest.fixture()
def secured(tmp_path, monkeypatch):
    """The ready router config with fresh certificates; yields the TLS endpoint."""
    for f in DEPLOY.glob("*.json5"):
        shutil.copy(f, tmp_path / f.name)
    certs = tmp_path / "certs"
    certs.mkdir()
    ca = make_ca(certs, "TIWM test CA", file="ca")
    for who in ("router", "perception", "runtime", "observer"):
        make_leaf(certs, who, ca)
    rogue = tmp_path / "rogue"
    rogue.mkdir()
    make_leaf(rogue, "perception", make_ca(rogue, "rogue CA"))  # right name, wrong CA
    monkeypatch.chdir(tmp_path)  # the configs' paths are relative, as deployed
    ep = f"tls/localhost:{free_port()}"
    router = spawn("tiwm-router", "--zenoh-config", "router.json5", "--listen", ep, cwd=tmp_path)
    assert wait_for(lambda: _can_open(ep, "observer.json5"), 20), stop(router)
    yield ep, tmp_path
    rc, _, err = stop(router)
    assert rc == 0, err


def _can_open(ep, config) -> bool:
    try:
        open_session(make_config([ep], "client", Path(config))).close()
        return True
    except TransportError:
        return False


def test_mutual_tls_refuses_clients_without_a_valid_certificate(secured):
    ep, root = secured
    assert _can_open(ep, "perception.json5")
    (root / "nocert.json5").write_text('{transport: {link: {tls: {root_ca_certificate: "certs/ca.pem"}}}}')
    with pytest.raises(TransportError):
        open_session(make_config([ep], "client", Path("nocert.json5")))
    (root / "rogue.json5").write_text(
        (root / "perception.json5").read_text().replace("certs/perception", "rogue/perception")
    )
    with pytest.raises(TransportError):
        open_session(make_config([ep], "client", Path("rogue.json5")))
    with pytest.raises(TransportError):  # plain TCP to a TLS listener
        open_session(make_config([ep.replace("tls/", "tcp/")], "client"))


def test_access_control_lets_only_perception_put_scenes_and_only_the_runtime_put_plans(secured):
    ep, _ = secured
    sessions = {
        who: open_session(make_config([ep], "client", Path(f"{who}.json5")))
        for who in ("perception", "runtime", "observer")
    }
    got: dict[str, list[bytes]] = {"scene": [], "plan": []}
    try:
        runtime, observer = sessions["runtime"], sessions["observer"]
        runtime.declare_subscriber("tiwm/ego/scene", lambda s: got["scene"].append(s.payload.to_bytes()))
        observer.declare_subscriber("tiwm/ego/plan", lambda s: got["plan"].append(s.payload.to_bytes()))
        time.sleep(0.5)
        for _ in range(5):
            sessions["perception"].put("tiwm/ego/scene", b"perception")
            sessions["observer"].put("tiwm/ego/scene", b"intruder")  # valid certificate, wrong role
            runtime.put("tiwm/ego/plan", b"runtime")
            sessions["perception"].put("tiwm/ego/plan", b"forged plan")
            time.sleep(0.05)
        assert wait_for(lambda: len(got["scene"]) >= 5 and len(got["plan"]) >= 5, 5)
        time.sleep(0.3)
        assert set(got["scene"]) == {b"perception"} and set(got["plan"]) == {b"runtime"}
    finally:
        for s in sessions.values():
            s.close()


# --- detached bundle signatures ------------------------------------------------------------------
def _runtime(*args: str) -> tuple[int, str, str]:
    return finish(spawn("tiwm-runtime", "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--quiet", *args), 60)


def test_runtime_with_a_trusted_key_serves_only_bundles_that_key_signed(fp32_bundle, tmp_path):
    from tiwm.io.bundle.signing import generate_key, sign_bundle

    bundle = tmp_path / "bundle"
    shutil.copytree(fp32_bundle, bundle)
    pub = generate_key(tmp_path / "vehicle.key")
    other_pub = generate_key(tmp_path / "other.key")
    rc, out, err = finish(spawn("tiwm-sign", "sign", "--key", str(tmp_path / "vehicle.key"), str(bundle)), 60)
    assert rc == 0 and (bundle / "manifest.json.sig").stat().st_size == 64, err

    rc, out, err = _runtime("--model", str(bundle), "--trusted-key", str(pub), "--duration", "1")
    assert rc == 0 and "Traceback" not in err, err
    rc, out, err = _runtime("--model", str(bundle), "--trusted-key", str(other_pub), "--duration", "1")
    assert rc == 2 and "signature does not match" in err and "Traceback" not in err

    # the manifest edited after signing (hashes re-computed to pass the sha256 check): refused
    manifest = (bundle / "manifest.json").read_text()
    (bundle / "manifest.json").write_text(manifest.replace('"fp32"', '"fp32" ', 1))
    rc, out, err = _runtime("--model", str(bundle), "--trusted-key", str(pub), "--duration", "1")
    assert rc == 2 and "signature does not match" in err
    (bundle / "manifest.json").write_text(manifest)

    (bundle / "manifest.json.sig").unlink()
    rc, out, err = _runtime("--model", str(bundle), "--trusted-key", str(pub), "--duration", "1")
    assert rc == 2 and "unsigned bundle" in err and "Traceback" not in err
    sign_bundle(bundle, tmp_path / "vehicle.key")
    rc, out, err = _runtime("--model", str(bundle), "--trusted-key", str(tmp_path / "vehicle.key"), "--duration", "1")
    assert rc == 2 and "not a readable PEM public key" in err  # the private key by mistake: a clear error
