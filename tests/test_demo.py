"""The Quick start's main job: tiwm-demo runs router, scenes, runtime and CAN monitor end to end."""

from __future__ import annotations

import json

import pytest
from helpers import finish, spawn

from tiwm.io.host.netns import namespace_unavailable

pytestmark = pytest.mark.system  # real processes, sessions and buses


def test_demo_plans_every_scene_after_warm_up_and_the_monitor_decodes_them(fp32_bundle):
    why = namespace_unavailable()
    if why:
        pytest.skip(why)
    rc, out, err = finish(spawn("tiwm-demo", "--model", str(fp32_bundle), "--fp32", "--duration", "8"), 240)
    assert rc == 0 and "Traceback" not in err, err[-3000:]
    lines = {
        line.split(" {", 1)[0]: json.loads("{" + line.split(" {", 1)[1])
        for line in out.splitlines()
        if line.startswith(("tiwm-runtime: counters {", "tiwm-canmon: summary {"))
    }
    counters, monitor = lines["tiwm-runtime: counters"], lines["tiwm-canmon: summary"]
    assert "tiwm-runtime: counters reconcile: every scene and every plan in exactly one bucket" in out
    assert counters["received"] == 80 and counters["planned"] == 80 - 15 and counters["rejected"] == 0
    assert monitor["plans"] == counters["plans_sent"] == 65 and monitor["errors"] == {}
    assert monitor["lost_frames"] == 0 and monitor["heartbeats"] > 0
    # no --budget-ms: the budget follows from the tick the runtime measured at start, and it says so
    start = next(line for line in out.splitlines() if line.startswith("tiwm-runtime: budget "))
    assert " ms (auto: 2 x the median of the warm tick p50 " in start and "WARNING" not in out
