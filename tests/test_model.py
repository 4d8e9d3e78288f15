"""TIWM in torch: shapes, the split, causality, size, losses, checkpoints."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from tiwm.export.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from tiwm.export.model import TIWM, ModelConfig, count_parameters, intent_alignment_loss, trajectory_loss  # noqa: E402
from tiwm.io.bundle.spec import preset  # noqa: E402
from tiwm.world.dataset import synthetic_sequences  # noqa: E402

PAPER_PARAMS = 12.45e6


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TIWM(preset("tiwm")).eval()


@pytest.fixture(scope="module")
def bev(model):
    seqs = synthetic_sequences(model.spec, [3], 4)
    return torch.from_numpy(seqs.frames)  # [1, 4, C, H, W], drawn scenes


def test_shapes(model, bev):
    spec = model.spec
    with torch.no_grad():
        tokens, attn = model.encoder.forward_with_attention(bev[0])
        out = model.planner.forward_all(tokens[None])
    assert tokens.shape == (4, spec.tokens.count, spec.tokens.dim)
    assert attn.shape == (4, spec.tokens.count, 7, 7)
    assert torch.allclose(attn.flatten(2).sum(-1), torch.ones(4, spec.tokens.count), atol=1e-5)
    assert out["trajectory"].shape == (1, spec.trajectory.points, 2)
    assert out["belief"].shape == (1, 4, spec.tokens.count, spec.tokens.dim)
    assert out["intent"].shape == (1, spec.tokens.count, spec.tokens.dim)
    assert torch.allclose(out["primitive_weights"].sum(-1), torch.ones(1), atol=1e-5)


def test_full_equals_planner_over_stacked_encodings(model, bev):
    with torch.no_grad():
        full = model(bev)
        stacked = torch.stack([model.encoder(bev[:, k]) for k in range(4)], dim=1)
        split = model.planner(stacked)
    assert torch.allclose(full, split, atol=1e-6)


def test_causality_newest_frame_leaves_earlier_beliefs(model, bev):
    with torch.no_grad():
        tokens = model.encode_frames(bev)
        changed = tokens.clone()
        changed[:, -1] = torch.randn_like(changed[:, -1])
        a, b = model.planner.forward_all(tokens), model.planner.forward_all(changed)
    assert torch.allclose(a["belief"][:, :3], b["belief"][:, :3], atol=1e-6)
    assert not torch.allclose(a["belief"][:, 3], b["belief"][:, 3], atol=1e-4)
    assert not torch.allclose(a["intent"], b["intent"], atol=1e-4)


def test_parameter_count_matches_paper(model):
    n = count_parameters(model)
    print(f"TIWM parameters: {n:,}")
    assert abs(n - PAPER_PARAMS) / PAPER_PARAMS <= 0.05


def test_losses():
    a = torch.randn(2, 80, 2)
    assert trajectory_loss(a, a).item() == 0.0
    assert trajectory_loss(a, a + 1).item() > 0.0
    t = torch.randn(2, 16, 8)
    assert intent_alignment_loss(t, 3 * t).item() == pytest.approx(0.0, abs=1e-5)
    assert intent_alignment_loss(t, -t).item() == pytest.approx(2.0, abs=1e-4)


def test_checkpoint_round_trip(tmp_path, model, bev):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, model, meta={"note": "test"})
    loaded, meta = load_checkpoint(path)
    assert meta == {"note": "test"}
    with torch.no_grad():
        assert torch.equal(loaded(bev), model(bev))


def test_checkpoint_that_does_not_fit_names_keys_and_shapes(tmp_path, model):
    path = tmp_path / "bad.pt"
    small = TIWM(preset("tiwm"), ModelConfig(layers=1, head_hidden=128))
    save_checkpoint(path, small)
    blob = torch.load(path, weights_only=True)
    blob["model_config"] = ModelConfig().to_dict()  # claims the default architecture
    torch.save(blob, path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    text = str(err.value)
    assert "missing keys" in text and "planner.chain.layers.1" in text
    assert "shape mismatches" in text and "planner.head.0.weight" in text


def test_checkpoint_garbage_and_wrong_spec(tmp_path, model):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot be read safely"):
        load_checkpoint(junk)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    path = tmp_path / "ck.pt"
    save_checkpoint(path, model)
    with pytest.raises(CheckpointError, match="nuplan"):
        load_checkpoint(path, preset("nuplan"))


def test_checkpoint_with_code_is_refused(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"format": "tiwm-checkpoint/1", "obj": ModelConfig()}, path)  # a pickled class
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(path)
