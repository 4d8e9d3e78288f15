"""tiwm-train, tiwm-eval and tiwm-viz on tiny data: resumable, seeded, data-parallel."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

TINY = ["--train-scenes", "3", "--val-scenes", "1", "--val-every", "2", "--batch", "1", "--bf16", "off"]


def _train(out, cache, *extra, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "tiwm.train.train", "--out", str(out), "--cache", str(cache), *TINY, *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_seeded_runs_reproduce_and_resume(tmp_path):
    cache = tmp_path / "cache"
    a = _train(tmp_path / "a", cache, "--steps", "2", "--threads", "1")
    b = _train(tmp_path / "b", cache, "--steps", "2", "--threads", "1")
    assert a.returncode == 0 and b.returncode == 0, a.stderr[-2000:] + b.stderr[-2000:]
    wa = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["state_dict"]
    wb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    res = _train(tmp_path / "a", cache, "--steps", "4", "--threads", "1", "--resume")
    assert res.returncode == 0, res.stderr[-2000:]
    log = json.loads((tmp_path / "a" / "train_log.json").read_text())
    assert [h["step"] for h in log["history"]] == [2, 4]  # continued from step 2, not from 0
    assert "validation ADE" in res.stdout
    cut = _train(tmp_path / "a", cache, "--steps", "40", "--threads", "1", "--resume", "--max-minutes", "1e-6")
    assert cut.returncode == 0, cut.stderr[-2000:]
    log = json.loads((tmp_path / "a" / "train_log.json").read_text())
    assert [h["step"] for h in log["history"]] == [2, 4, 5]  # cut after one step: its curve ends there
    assert log["history"][-1]["val_ade_m"] == log["final_val"]["ade_m"]


def test_data_parallel_with_two_processes(tmp_path):
    res = _train(tmp_path / "ddp", tmp_path / "cache", "--steps", "2", "--ddp", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    ck = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert ck["meta"]["training"]["processes"] == 2 and ck["meta"]["step"] == 2


def test_a_warm_start_from_an_embedded_checkpoint_keeps_its_curve(tmp_path):
    cache = tmp_path / "cache"
    assert _train(tmp_path / "a", cache, "--steps", "2", "--threads", "1").returncode == 0
    (tmp_path / "eval.json").write_text("{}")
    embedded = tmp_path / "embedded.pt"
    cmd = [sys.executable, "-m", "tiwm.export.embed", "--checkpoint", str(tmp_path / "a" / "last.pt")]
    cmd += ["--evaluation", str(tmp_path / "eval.json"), "--out", str(embedded)]
    assert subprocess.run(cmd, capture_output=True, timeout=300).returncode == 0
    res = _train(tmp_path / "b", cache, "--steps", "1", "--threads", "1", "--init", str(embedded))
    assert res.returncode == 0, res.stderr[-2000:]
    init = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["meta"]["training"]["init"]
    assert init["steps"] == 2 and init["minutes"] is not None
    assert list(init["validation_ade_m_by_step"]) == [2]


def test_stop_line_sequences_join_the_training_data(tmp_path):
    res = _train(tmp_path / "s", tmp_path / "cache", "--steps", "1", "--threads", "1", "--stop-line-scenes", "1")
    assert res.returncode == 0, res.stderr[-2000:]
    data = torch.load(tmp_path / "s" / "last.pt", weights_only=True)["meta"]["training"]["data"]
    assert "seeds 5000000..5000000 with the ego spawned 15..45 m before its stop line" in data
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == [
        "stopline-tiwm-5000000-1x16.npz",
        "train-tiwm-0-3x16.npz",
        "val-tiwm-1000000-1x16.npz",
    ]


def test_a_campaign_stretch_is_published_in_fp16_and_the_next_goes_on_from_it(tmp_path):
    """scripts/train-demo-v4: a stretch on the recovery scenes, published into the repository, and the
    next one on another machine (a fresh run directory) going on from the published checkpoint."""
    cache, campaign = tmp_path / "cache", tmp_path / "campaign"
    first = _train(tmp_path / "a", cache, "--steps", "2", "--threads", "1", "--recovery-scenes", "1")
    assert first.returncode == 0, first.stderr[-2000:]
    assert "recovery-tiwm-8000000-1x16.npz" in {p.name for p in cache.iterdir()}
    cmd = [sys.executable, "-m", "tiwm.train.campaign", "publish", "--run", str(tmp_path / "a"), "--to", str(campaign)]
    assert subprocess.run(cmd, capture_output=True, timeout=120).returncode == 0
    published = torch.load(campaign / "checkpoint.pt", weights_only=True)
    assert {v.dtype for v in published["state_dict"].values() if v.is_floating_point()} == {torch.float16}
    assert "optimizer" not in published["meta"] and published["meta"]["step"] == 2
    assert "8000000..8000000 with the ego pushed off its lane centre" in published["meta"]["training"]["data"]

    again = _train(
        tmp_path / "b",
        cache,
        "--steps",
        "2",
        "--threads",
        "1",
        "--resume",
        "--resume-from",
        str(campaign / "checkpoint.pt"),
    )
    assert again.returncode == 0, again.stderr[-2000:]
    kept = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(kept[k], v.float()) for k, v in published["state_dict"].items() if v.is_floating_point())
    on = _train(
        tmp_path / "b",
        cache,
        "--steps",
        "4",
        "--threads",
        "1",
        "--resume",
        "--resume-from",
        str(campaign / "checkpoint.pt"),
    )
    assert on.returncode == 0, on.stderr[-2000:]
    assert [h["step"] for h in json.loads((tmp_path / "b" / "train_log.json").read_text())["history"]] == [2, 4]
    assert subprocess.run([*cmd[:5], str(tmp_path / "b"), *cmd[6:]], capture_output=True, timeout=120).returncode == 0
    curve = json.loads((campaign / "curve.json").read_text())
    assert [(s["steps_from"], s["step"]) for s in curve["stretches"]] == [(0, 2), (2, 4)]
    assert [h["step"] for h in curve["history"]] == [2, 4] and curve["stretches"][0]["machine"]
    assert [[h["step"] for h in s["curve"]] for s in curve["stretches"]] == [[2], [4]]


def test_a_stretch_that_goes_on_from_an_earlier_one_than_the_last_starts_there():
    from tiwm.train.campaign import stretch_start

    stretches = [{"step": 437, "minutes_total": 25.1}, {"step": 1232, "minutes_total": 80.4}]
    branch = [{"step": s, "minutes": m} for s, m in ((250, 14.4), (437, 25.13), (500, 29.2), (750, 48.6))]
    assert stretch_start(stretches, branch) == 437
    line = [(250, 14.4), (437, 25.13), (1000, 63.1), (1232, 80.4), (1500, 99.0)]
    assert stretch_start(stretches, [{"step": s, "minutes": m} for s, m in line]) == 1232
    assert stretch_start([], branch) == 0
    # a branch that passes the step where another one ended did not go on from it
    assert stretch_start(stretches, [*branch, {"step": 1232, "minutes": 70.0}]) == 437


def test_eval_and_viz(tmp_path, int8_bundle):
    bundle, _ = int8_bundle
    out = tmp_path / "eval.json"
    res = subprocess.run(
        [sys.executable, "-m", "tiwm.train.evaluate", "--bundle", str(bundle), "--scenes", "1", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    r = json.loads(out.read_text())
    assert r["windows"] == 13 and r["ade_m"] > 0 and r["fde_m"] > 0 and r["stand_still_ade_m"] > 0
    lo, hi = r["ade_ci95_m"]
    assert lo == pytest.approx(r["ade_m"]) == hi  # one scene: resampling scenes cannot move the mean
    assert sum(m["windows"] for m in r["by_situation"].values()) == 13
    from tiwm.export.checkpoint import save_checkpoint
    from tiwm.export.model import TIWM
    from tiwm.io.bundle.spec import preset

    ck = tmp_path / "ck.pt"
    save_checkpoint(ck, TIWM(preset("tiwm")), {})
    for name, frames in (("v.png", 1), ("v.gif", 2)):
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "tiwm.train.viz",
                "--checkpoint",
                str(ck),
                "--frames",
                str(frames),
                "--out",
                str(tmp_path / name),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert res.returncode == 0, res.stderr
        assert (tmp_path / name).stat().st_size > 20_000


def test_eval_situations_and_scene_bootstrap():
    import numpy as np

    from tiwm.train.evaluate import ade_ci95, situations

    t = np.arange(1, 81)[:, None] * 0.1
    standing = np.zeros((80, 2))
    driving = np.hstack([8.0 * t, np.zeros_like(t)])
    stopping = np.hstack([np.minimum(8.0 * t - 2.0 * t**2, 8.0), np.zeros_like(t)])  # 8 m/s, halts at 2 s
    kinds = situations(np.stack([standing, stopping, driving]), dt_s=0.1)
    assert {k: m.tolist() for k, m in kinds.items()} == {
        "standing": [True, False, False],
        "stopping": [False, True, False],
        "driving": [False, False, True],
    }
    gt = np.zeros((4, 80, 2))
    pred = gt + np.array([1.0, 1.0, 3.0, 3.0])[:, None, None] * [1.0, 0.0]  # scene 0: 1 m off, scene 1: 3 m
    lo, hi = ade_ci95(pred, gt, scene=np.array([0, 0, 1, 1]))
    assert lo == pytest.approx(1.0) and hi == pytest.approx(3.0)  # only all-0 or all-1 resamples reach the ends


def test_floor_rollouts_replay_the_simulator_exactly():
    """The floor's rule planners run from copies of the simulator; a copy must replay the truth."""
    from tiwm.train.floor import measure

    r = measure(3)
    assert r["windows"] == 39 and r["replay_checked_windows"] >= 39
    assert r["replay_max_error_m"] < 1e-3
    assert 0.0 <= r["floor_ade_m"] <= r["blind_rule_ade_m"]["best"] + 1e-9 or r["hidden_order_windows"] == 0
    assert r["observable_rule_ade_m"] < 1.0  # the history holds what the rules need


def test_chunked_rasterization_equals_one_pass(monkeypatch):
    """tiwm-train rasterizes large sets in chunks; the uint8 frames must not depend on the chunk size."""
    import numpy as np

    from tiwm.io.bundle.spec import preset
    from tiwm.train import train as trainer

    spec = preset("tiwm")
    whole = trainer.load_or_make(spec, [0, 1, 2], 3, None, "t")
    monkeypatch.setattr(trainer, "RASTER_CHUNK", 2)
    chunked = trainer.load_or_make(spec, [0, 1, 2], 3, None, "t")
    assert whole.frames.dtype == np.uint8 and whole.frames.any()
    np.testing.assert_array_equal(whole.frames, chunked.frames)
    np.testing.assert_array_equal(whole.futures, chunked.futures)
    np.testing.assert_array_equal(whole.valid, chunked.valid)


def test_the_step_speedups_change_how_fast_not_what():
    """Mirroring the uint8 frames and scaling once gives the float path's batch bit for bit; the
    channels_last model gives the NCHW model's trajectories within float rounding."""
    import numpy as np

    from tiwm.export.model import TIWM, ModelConfig
    from tiwm.io.bundle.spec import preset
    from tiwm.train.train import StepOptions, make_batch, windows_forward
    from tiwm.world.dataset import RasterSequences

    rng = np.random.default_rng(0)
    spec = preset("tiwm")
    data = RasterSequences(
        rng.integers(0, 256, (3, 5, *spec.raster_shape), dtype=np.uint8),
        rng.normal(size=(3, 5, spec.trajectory.points, 2)).astype(np.float32),
        np.ones((3, 5), bool),
        [0, 1, 2],
    )
    idx = np.array([2, 0])
    batches = [
        make_batch(data, idx, 4, True, torch.Generator().manual_seed(7), opts)
        for opts in (StepOptions.baseline(), StepOptions())
    ]
    for old, new in zip(*batches):
        assert torch.equal(old, new)
    torch.manual_seed(0)
    model = TIWM(spec, ModelConfig()).eval()
    with torch.no_grad():
        nchw = windows_forward(model, batches[0][0], 4)
        nhwc = windows_forward(model.to(memory_format=torch.channels_last), batches[0][0], 4)
    assert torch.allclose(nchw, nhwc, atol=1e-4)


def _visited_run(run, seed: int, drift_m_per_s: float = 0.5, slow: float = 0.8):
    """A closed-loop run as tiwm-sim keeps it, of a policy that drifts left of the expert's log from the
    take-over on (up to 1 m) at a fraction of its speed: result.json's scenario and history.npz's rows."""
    import numpy as np

    from tiwm.sim.scenario import ExpertLog, Scenario

    sc = Scenario(seed, start="approach", duration_s=6.0)
    log = ExpertLog.record(sc).ego[: sc.steps]
    t = np.arange(sc.steps) / 20.0
    left = np.clip((t - sc.lead_in_s) * drift_m_per_s, 0.0, 1.0)
    rows = np.zeros((sc.steps, 10))
    rows[:, 0], rows[:, 3] = t, log[:, 2]
    rows[:, 1] = log[:, 0] - left * np.sin(log[:, 2])
    rows[:, 2] = log[:, 1] + left * np.cos(log[:, 2])
    rows[:, 4] = np.where(t >= sc.lead_in_s, slow, 1.0) * log[:, 3]
    run.mkdir(parents=True)
    (run / "result.json").write_text(json.dumps({"scenario": sc.to_dict()}))
    np.savez(run / "history.npz", rows=rows)
    return sc, rows


def test_visited_states_are_labelled_by_the_rule_driver_from_where_the_policy_left_the_ego(tmp_path):
    """DAgger's data: each frame drawn with the ego where the policy had it, labelled with the rule
    driver's 8 s from that pose and speed (not the log's future from the log's pose), which steers back
    to the lane centre; runs on seeds other sets use are refused."""
    import numpy as np

    from tiwm.io.bundle.spec import preset
    from tiwm.train.visited import VISITED_SEEDS_FROM, VisitedError, runs_in, visited_sequences
    from tiwm.world.synthetic import box_centre

    sc, rows = _visited_run(tmp_path / "out" / "run", VISITED_SEEDS_FROM + 2)  # 33 m short of its stop line
    seqs = visited_sequences(preset("tiwm"), runs_in(tmp_path / "out"), 8)
    assert seqs.frames.shape[:2] == (1, 8) and seqs.frames.dtype == np.uint8 and seqs.seeds == [sc.seed]
    assert seqs.valid.all()
    path = sc.world().ego.path  # the ego's route
    for j in range(4, 8):  # the frames after the take-over: the ego left of the log, slower
        step = sc.engage_step + (j - 3) * 10
        x, y, yaw, v = rows[step, 1:5]
        assert np.allclose(seqs.poses[0, j, 1:], (x, y, yaw))
        fut = seqs.futures[0, j]
        assert np.hypot(*fut[0]) < v * 0.1 + 0.2  # it starts where the ego is ...
        assert abs(np.hypot(*fut[4]) / 0.5 - v) < 1.0  # ... at its speed
        c, s = np.cos(yaw), np.sin(yaw)
        wx, wy = x + c * fut[:, 0] - s * fut[:, 1], y + s * fut[:, 0] + c * fut[:, 1]
        end = path.at(path.project(wx[-1], wy[-1])[0])[2]  # back in lane: its heading is the lane's
        centres = [box_centre((x, y, yaw)), box_centre((wx[-1], wy[-1], end))]
        off = [abs(path.project(px, py)[1]) for px, py, _ in centres]
        assert off[0] > 0.2 and off[1] < 0.1  # and goes back to the lane centre
    res = _train(
        tmp_path / "t", tmp_path / "cache", "--steps", "1", "--threads", "1", "--visited", str(tmp_path / "out")
    )
    assert res.returncode == 0, res.stderr[-2000:]
    data = torch.load(tmp_path / "t" / "last.pt", weights_only=True)["meta"]["training"]["data"]
    assert f"the states the runtime visited in the closed-loop runs of {tmp_path / 'out'}" in data
    _visited_run(tmp_path / "held" / "run", 6_000_001)
    with pytest.raises(VisitedError, match="not a visited-states seed"):
        visited_sequences(preset("tiwm"), runs_in(tmp_path / "held"), 8)
    with pytest.raises(VisitedError, match="no closed-loop runs"):
        runs_in(tmp_path / "nothing")
