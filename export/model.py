"""TIWM as the paper gives it: Sparse Token Learner, Intent Chain, Multi-Modal Motion decoder.

Two modules make the deployment split: FrameEncoder(bev) -> tokens [N, D] runs once per frame,
IntentPlanner(tokens [F, N, D]) -> trajectory [P, 2] runs once per tick over the token ring.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tiwm.io.bundle.spec import Spec

# Finite, so that calibration statistics and int8 stay finite (docs/architecture.md, "The model").
MASK_NEG = -1.0e4
# The head predicts trajectories in units of 10 m: 8 s futures span tens of metres, and a unit-scale
# output would make SmoothL1's bounded gradient crawl towards them.
OUTPUT_SCALE_M = 10.0


@dataclass(frozen=True)
class ModelConfig:
    """Architecture hyperparameters not fixed by the I/O spec."""

    learner_hidden: int = 128
    layers: int = 2
    heads: int = 8
    ff_dim: int = 256
    primitives: int = 16
    head_hidden: int = 256
    dropout: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**d)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 trunk (He et al. 2016) without pooling or fc: [B, C, 224, 224] -> [B, 512, 7, 7]."""

    out_channels = 512

    def __init__(self, in_channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths, layers, cin = (64, 128, 256, 512), [], 64
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(cin, w, stride), BasicBlock(w, w, 1)))
            cin = w
        self.layer1, self.layer2, self.layer3, self.layer4 = layers

    def forward(self, x):
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class FrameEncoder(nn.Module):
    """Sparse Token Learner: T = sum_hw Softmax_hw(phi(X)) * X, phi = Conv2(ReLU(Conv1(X))).

    Each token also carries where it looked: the centroid of its attention map (x, y in
    [-1, 1]). Pooling alone is blind to position, and without ego status the planner reads the
    ego's motion from how the scene moves between frames. (A documented addition to the paper.)
    """

    def __init__(self, spec: Spec, cfg: ModelConfig):
        super().__init__()
        n, d = spec.tokens.count, spec.tokens.dim
        self.backbone = ResNet18(spec.channels)
        c = ResNet18.out_channels
        self.phi = nn.Sequential(nn.Conv2d(c, cfg.learner_hidden, 1), nn.ReLU(), nn.Conv2d(cfg.learner_hidden, n, 1))
        h = w = spec.raster.height // 32
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.flatten(), ys.flatten()], dim=1), persistent=False)  # [hw, 2]
        self.proj = nn.Linear(c + 2, d)  # tokens live in the planner's width D

    def forward_with_attention(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.backbone(bev)  # [B, C, h, w]
        b, c, h, w = x.shape
        attn = torch.softmax(self.phi(x).flatten(2), dim=-1)  # [B, N, hw]
        pooled = torch.bmm(attn, x.flatten(2).transpose(1, 2))  # [B, N, C]
        where = attn @ self.grid  # type: ignore[operator]  # a buffer, a Tensor  # [B, N, 2] centroids
        return self.proj(torch.cat([pooled, where], dim=-1)), attn.view(b, -1, h, w)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.forward_with_attention(bev)[0]


def block_causal_mask(frames: int, n: int) -> torch.Tensor:
    """Additive mask over Concat(T_{t-F+1..t}, Q): frame k sees frames <= k; Q sees all and itself."""
    block = torch.arange(frames + 1).repeat_interleave(n)  # block index per position, Q = frames
    allowed = block[None, :] <= block[:, None]
    return torch.where(allowed, 0.0, MASK_NEG).to(torch.float32)


class IntentPlanner(nn.Module):
    """Intent Chain (TransformerEncoder with a block-causal mask) + Multi-Modal Motion decoder."""

    def __init__(self, spec: Spec, cfg: ModelConfig):
        super().__init__()
        f, n, d = spec.history.frames, spec.tokens.count, spec.tokens.dim
        self.frames, self.n, self.points = f, n, spec.trajectory.points
        self.query = nn.Parameter(torch.randn(n, d) * 0.02)  # Q, the learnable future query
        self.frame_embed = nn.Parameter(torch.randn(f + 1, d) * 0.02)
        self.token_embed = nn.Parameter(torch.randn(n, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True)
        self.chain = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.chain_norm = nn.LayerNorm(d)
        self.register_buffer("mask", block_causal_mask(f, n), persistent=False)
        # Multi-Modal Motion: w = Softmax(Phi(I_{t+1})) fuses the primitive bank.
        self.primitives = nn.Parameter(torch.randn(cfg.primitives, d) * 0.02)
        self.gate = nn.Linear(d, cfg.primitives)
        self.cross_attn = nn.MultiheadAttention(d, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.fuse_norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, cfg.head_hidden), nn.GELU(), nn.Linear(cfg.head_hidden, self.points * 2))

    def forward_all(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        b, f, n, d = tokens.shape
        q = self.query.expand(b, 1, n, d)
        seq = torch.cat([tokens, q], dim=1) + self.frame_embed[None, :, None, :] + self.token_embed[None, None]
        out = self.chain_norm(self.chain(seq.reshape(b, (f + 1) * n, d), mask=self.mask))
        out = out.view(b, f + 1, n, d)
        belief, intent = out[:, :f], out[:, f]  # B_{t-F+1..t}, I_{t+1}
        weights = torch.softmax(self.gate(intent.mean(dim=1)), dim=-1)  # [B, K]
        fused = (weights @ self.primitives)[:, None, :]  # [B, 1, D]
        memory = torch.cat([belief[:, -1], intent], dim=1)  # [B_t, I_{t+1}]
        refined, _ = self.cross_attn(fused, memory, memory, need_weights=False)
        z = self.fuse_norm(fused + refined)[:, 0]
        trajectory = self.head(z).view(b, self.points, 2) * OUTPUT_SCALE_M
        return {"trajectory": trajectory, "belief": belief, "intent": intent, "primitive_weights": weights}

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.forward_all(tokens)["trajectory"]


class TIWM(nn.Module):
    """The monolithic model: bev [B, F, C, H, W] -> trajectory [B, P, 2]."""

    def __init__(self, spec: Spec, cfg: ModelConfig | None = None):
        super().__init__()
        self.spec, self.cfg = spec, cfg or ModelConfig()
        self.encoder = FrameEncoder(spec, self.cfg)
        self.planner = IntentPlanner(spec, self.cfg)

    def encode_frames(self, bev: torch.Tensor) -> torch.Tensor:
        b, f = bev.shape[:2]
        return self.encoder(bev.flatten(0, 1)).view(b, f, self.spec.tokens.count, self.spec.tokens.dim)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.planner(self.encode_frames(bev))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def trajectory_loss(pred: torch.Tensor, target: torch.Tensor, weight: float = 1.0) -> torch.Tensor:
    """The paper's objective: lambda_traj * SmoothL1(tau_hat, tau_gt)."""
    return weight * F.smooth_l1_loss(pred, target)


def intent_alignment_loss(intent: torch.Tensor, next_tokens: torch.Tensor, weight: float = 1.0) -> torch.Tensor:
    """Ablation: lambda_intent * ||normalize(I_{t+1}) - normalize(T^gt_{t+1})||_2 (hurt in the paper)."""
    diff = F.normalize(intent, dim=-1) - F.normalize(next_tokens, dim=-1)
    return weight * diff.norm(dim=-1).mean()
