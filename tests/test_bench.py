"""tiwm-bench: --quick writes valid JSON with every variant; the harness's clocks are honest."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from tiwm.calibration.timing import interleaved
from tiwm.runtime.loop import Stopwatch

pytestmark = pytest.mark.system  # real processes, sessions and buses

VARIANTS = {"torch-full", "torch-ring", "cpu-fp32-full", "cpu-fp32-ring", "cpu-int8-ring"}


def test_quick_run_writes_valid_json_with_every_variant(int8_bundle, tmp_path):
    bundle, _ = int8_bundle
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "tiwm.bench.run",
            "--quick",
            "--fp32",
            str(bundle / "fp32"),
            "--int8",
            str(bundle),
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads((tmp_path / "bench.json").read_text())
    from tiwm.engine import openvino_device, openvino_native

    have_ov = openvino_device()[0] is not None
    assert VARIANTS <= set(r["variants"])
    if have_ov:  # the product, on the engine auto picks, and the peer a user would assemble
        assert r["product"] == "openvino-int8-ring" and {
            "openvino-fp32-ring",
            "openvino-bf16-ring",
            "bare-openvino-int8-ring",
        } <= set(r["variants"])
    elif openvino_native()[0] is not None:  # auto's choice here: the faster of the CPU EP and OpenVINO's runtime
        pair = {k: r["variants"][k]["p50"] for k in ("cpu-int8-ring", "openvino-native-int8-ring")}
        assert r["product"] == min(pair, key=pair.get) and "bare-openvino-int8-ring" in r["variants"]
    for name, v in r["variants"].items():
        assert v["n"] >= 10 and 0 < v["p50"] <= v["p90"] <= v["p99"] <= v["p99.9"] <= v["max"], name
        assert v["engine"] and v["precision"] in ("fp32", "int8", "bf16"), name
    assert r["product_at_10hz"]["n"] >= 10 and r["efficiency"]["encoders"][r["product"]]["gmacs"] > 0
    assert r["machine"]["cores_used"] and "avx512_vnni" in r["machine"]["flags"]
    assert r["efficiency"]["encoder_gmac_per_frame"] > 1.5  # ResNet-18 at 224 px is ~1.8-2 GMAC
    e = r["efficiency"]  # the floor: the encoder's MACs at the measured MatMul peak of its precision
    assert e["encoder_floor_int8_ms"] == pytest.approx(e["encoder_gmac_per_frame"] / e["int8_matmul_gmacs"] * 1e3)
    for name, enc in e["encoders"].items():
        floor = e["encoder_floor_fp32_ms" if "fp32" in name else "encoder_floor_int8_ms"]
        assert enc["vs_floor"] == pytest.approx(enc["p50_ms"] / floor)
    assert (tmp_path / "bench.md").read_text().startswith("### tiwm-bench")
    assert (tmp_path / "latency_cdf.png").stat().st_size > 10_000
    if "end_to_end" in r:
        main = r["end_to_end"]["main"]
        assert main["plans_received"] > 0 and main["end_to_end_ms"]["p50"] > 0
        assert set(main["stages_ms"]) == {
            "decode",
            "raster",
            "encode",
            "plan",
            "post",
            "check",
            "pack",
            "send",
            "control",
        }
        assert main["can_errors"] == {} and (tmp_path / "stages.png").is_file()
        assert set(r["goals"]) == {
            "compute_path_p50_ms",
            "compute_path_p99_ms",
            "compute_path_vs_tick_p50",
            "compute_path_vs_tick_p99",
            "speedup_vs_torch_full_p50",
            "tick_vs_bare_openvino_p50",
            "in_loop_inference_vs_alone_p50",
            "encoder_share_of_int8_matmul",
        }
        for name, g in r["goals"].items():  # each measured, met or missed by a stated distance
            if name == "tick_vs_bare_openvino_p50" and not have_ov:
                continue  # no peer to compare against
            assert g["value"] is not None and (g["met"] or g["distance"] > 0), name
        assert main["compute_path_ms"]["n"] > 0 and main["compute_path_ms"]["p50"] > 0
        assert main["bus_time_ms"]["frames"] == 83 and main["bus_time_ms"]["min_ms"] > 18
        engine = main["engine"].split()[1]  # the one auto ran: the EP where it has a device, else the faster one
        assert engine == "openvino" if have_ov else engine in ("cpu", "openvino-native")
    else:
        assert "end_to_end" in r["notes"]


def test_interleaved_reports_a_known_sleep_in_its_variant():
    times = interleaved({"sleep": lambda: time.sleep(0.005), "noop": lambda: None}, reps=10, warmup=1)
    assert len(times["sleep"]) == len(times["noop"]) == 10
    assert min(times["sleep"]) >= 5.0  # sleep never returns early
    assert max(times["noop"]) < min(times["sleep"])


def test_interleaved_rounds_rotate_so_each_variant_follows_every_other():
    calls: list[str] = []
    interleaved({k: (lambda k=k: calls.append(k)) for k in "ABC"}, reps=6, warmup=0)
    follows = {(a, b) for a, b in zip(calls, calls[1:])}
    assert calls[:6] == list("ABCBCA") and follows >= {(a, b) for a in "ABC" for b in "ABC" if a != b}


def test_runtime_stopwatch_puts_a_sleep_in_its_stage():
    sw = Stopwatch()
    sw.lap("decode")
    time.sleep(0.01)
    sw.lap("raster")
    sw.lap("encode")
    assert sw.ms["raster"] >= 10.0
    assert sw.ms["decode"] < sw.ms["raster"] and sw.ms["encode"] < sw.ms["raster"]


@pytest.mark.parametrize("value", [1, 2])
def test_percentiles_are_ordered(value):
    from tiwm.bench.e2e import percentiles

    p = percentiles([value] * 5 + [10 * value])
    assert p["n"] == 6 and p["p50"] == value and p["max"] == 10 * value
