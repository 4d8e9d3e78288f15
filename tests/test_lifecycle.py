"""Configuration errors fail fast, and a stop always stops: SIGTERM in every state of the runtime."""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import endpoint, spawn, spawn_router, stop

from tiwm.io.bundle.manifest import GRAPHS, sha256_file
from tiwm.io.host.netns import namespace_unavailable, run_in_namespace

pytestmark = pytest.mark.system  # real processes, sessions and buses

HERE = Path(__file__).parent
STOP_DEADLINE_S = 2.0  # the runtime's promise (tiwm.runtime.cli)


def _refused_at_start(*can_args: str, bundle: Path) -> tuple[int, str, float]:
    ep = endpoint()
    t0 = time.monotonic()
    proc = spawn("tiwm-runtime", "--zenoh", ep, "--model", str(bundle), *can_args)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err, time.monotonic() - t0


@pytest.mark.parametrize(
    "can_args, reason",
    [
        (("-i", "nosuchbus", "-c", "x"), 'Unknown interface type "nosuchbus"'),
        (("-i", "udp_multicast", "-c", "notanaddress"), "Name or service not known"),
    ],
)
def test_a_bad_can_configuration_is_one_line_and_exit_code_2(random_fp32_bundle, can_args, reason):
    rc, err, _ = _refused_at_start(*can_args, bundle=random_fp32_bundle)
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert (
        lines[0].startswith(f"tiwm-runtime: error: CAN: cannot open interface '{can_args[1]}' channel '{can_args[3]}'")
        and reason in lines[0]
    )
    assert "Traceback" not in err and "not properly shut down" not in err


def test_a_bad_limits_file_is_one_line_and_exit_code_2(random_fp32_bundle, tmp_path):
    bad = tmp_path / "limits.toml"
    bad.write_text("format = 'tiwm-vehicle-limits'\nversion = 2\n")
    rc, err, _ = _refused_at_start("--vehicle-limits", str(bad), bundle=random_fp32_bundle)
    assert rc == 2 and err.strip().count("\n") == 0 and "vehicle limits" in err and "name" in err, err


@pytest.mark.parametrize(
    "args, says",
    [
        (("--budget-ms", "-5"), "argument --budget-ms: -5 must be > 0"),
        (("--max-plan-age-ms", "0"), "argument --max-plan-age-ms: 0 must be > 0"),
        (("--realtime", "120"), "argument --realtime: 120 must be >= 0 and <= 99"),
        (("--cpus", "0,99"), "argument --cpus: CPUs 0,99 are not all of this process's"),
        (("--max-rate", "fast"), "argument --max-rate: 'fast' is not a number"),
    ],
)
def test_values_are_checked_at_start(random_fp32_bundle, args, says):
    rc, err, _ = _refused_at_start(*args, bundle=random_fp32_bundle)
    assert rc == 2 and says in err.strip().splitlines()[-1], err
    assert "Traceback" not in err


def test_a_zenoh_endpoint_without_its_protocol_is_one_line_that_says_what_one_looks_like(random_fp32_bundle):
    proc = spawn("tiwm-runtime", "--zenoh", "127.0.0.1:7447", "--model", str(random_fp32_bundle))
    _, err = proc.communicate(timeout=60)
    lines = [x for x in err.splitlines() if x.strip()]
    assert proc.returncode == 2 and len(lines) == 1, err
    assert "'127.0.0.1:7447' is not a Zenoh endpoint" in lines[0] and "tcp/127.0.0.1:7447" in lines[0]
    assert ".rs:" not in err and "Json5Err" not in err


@pytest.fixture(scope="module")
def stuck_bundle(random_fp32_bundle, tmp_path_factory):
    """The random-init bundle with an encoder whose every call runs for minutes (an ONNX Loop of
    matrix products), with the same inputs, outputs and shapes, and its manifest's hashes renewed."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    out = tmp_path_factory.mktemp("stuck") / "b"
    shutil.copytree(random_fp32_bundle, out)
    w = numpy_helper.from_array(np.full((256, 256), 1e-3, np.float32), "w")
    body = helper.make_graph(
        [helper.make_node("MatMul", ["s_in", "w"], ["s_out"]), helper.make_node("Identity", ["cond_in"], ["cond_out"])],
        "spin",
        [
            helper.make_tensor_value_info("i", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
            helper.make_tensor_value_info("s_in", TensorProto.FLOAT, [256, 256]),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("s_out", TensorProto.FLOAT, [256, 256]),
        ],
    )
    nodes = [
        helper.make_node("ReduceMean", ["bev"], ["m"], keepdims=0),  # the loop depends on the input: not folded
        helper.make_node("Add", ["w", "m"], ["s0"]),
        helper.make_node("Loop", ["trips", "", "s0"], ["s_final"], body=body),
        helper.make_node("ReduceSum", ["s_final"], ["total"], keepdims=0),
        helper.make_node("Mul", ["total", "zero"], ["nothing"]),
        helper.make_node("Flatten", ["bev"], ["flat"]),
        helper.make_node("Slice", ["flat", "starts", "ends", "axes"], ["head"]),
        helper.make_node("Reshape", ["head", "shape"], ["reshaped"]),
        helper.make_node("Add", ["reshaped", "nothing"], ["tokens"]),
    ]
    inits = [
        w,
        numpy_helper.from_array(np.array(10**7, np.int64), "trips"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
        numpy_helper.from_array(np.array([0], np.int64), "starts"),
        numpy_helper.from_array(np.array([16 * 256], np.int64), "ends"),
        numpy_helper.from_array(np.array([1], np.int64), "axes"),
        numpy_helper.from_array(np.array([-1, 16, 256], np.int64), "shape"),
    ]
    graph = helper.make_graph(
        nodes,
        "stuck-encoder",
        [helper.make_tensor_value_info("bev", TensorProto.FLOAT, ["batch", 7, 224, 224])],
        [helper.make_tensor_value_info("tokens", TensorProto.FLOAT, ["batch", 16, 256])],
        inits,
    )
    name = GRAPHS["encoder"][0]
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(out / name))
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["files"][name]["sha256"] = sha256_file(out / name)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


@pytest.mark.parametrize("case", ["serving", "bus_failing", "router_gone", "stuck_inference"])
def test_sigterm_ends_the_runtime_within_two_seconds(case, random_fp32_bundle, stuck_bundle, tmp_path):
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    bundle = stuck_bundle if case == "stuck_inference" else random_fp32_bundle
    out = tmp_path / f"{case}.json"
    res = run_in_namespace(f"{sys.executable} {HERE}/drivers/stop_driver.py {case} {bundle} {out}", timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["reached"], r["log"]
    assert r["rc"] == 0 and r["seconds"] <= STOP_DEADLINE_S, r
    assert "-> STOPPED" in r["log"] and "Traceback" not in r["log"], r["log"]
    if case == "stuck_inference":
        assert "did not stop within" in r["log"]  # ended from the main thread, the encoder still running
    # nothing it started outlives it: auto's probe process of the stuck bundle once ran on for half an hour
    end = time.monotonic() + 5.0
    while (left := _processes_naming(str(bundle))) and time.monotonic() < end:
        time.sleep(0.05)
    assert not left, left


def _processes_naming(text: str) -> list[str]:
    """The command lines of this machine's processes that contain `text`."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone meanwhile
            continue
        if text in args:
            found.append(args[:300])
    return found


def test_sigterm_while_the_router_was_never_there(random_fp32_bundle):
    """A peer whose endpoint never answers: stopped while it waits, warmed up, for a first scene."""
    proc = spawn("tiwm-runtime", "--zenoh", endpoint(), "--model", str(random_fp32_bundle))
    try:
        for line in proc.stdout:
            if "-> WARMING" in line:
                break
        t0 = time.monotonic()
        rc, out, err = stop(proc, timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0 and took <= STOP_DEADLINE_S and "-> STOPPED" in out, (rc, took, err[-2000:])


def test_router_cli_stops_on_sigterm():
    ep = endpoint()
    router = spawn_router(ep)
    t0 = time.monotonic()
    rc, _, err = stop(router)
    assert rc == 0 and time.monotonic() - t0 <= STOP_DEADLINE_S, err
