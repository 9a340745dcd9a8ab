"""VbPET-style relative-pose network (torch). Used by tools/train_vo_net.py and the ONNX parity test.

Not imported by the flightd package (which never imports torch): flightd runs the exported ONNX
through onnxruntime in `flightd.vo.learned.LearnedOdometry`.

Input, per step: two preprocessed RGBD frames stacked along channels, 1 x 8 x H x W (default
96 x 128): for prev then curr, RGB normalised ((x / 255 - 0.5) / 0.25) and inverse depth scaled by a
reference depth (DEPTH_REF_M / depth_m, invalid -> 0). `flightd.vo.learned.preprocess_frame` is
the one implementation of that, shared by training and runtime.

Graph (paper section III-B, Figs. 3-5):
  residual CNN (stride 8, 12 x 16 map)  ->  ACMix block (conv path + self-attention path that share the 1x1 q/k/v
  projections, mixed by two learned scalars)  ->  SPP (adaptive average pooling 4x4, 2x2, 1x1,
  concatenated: (16 + 4 + 1) * C features)  ->  FC  ->  LSTM cell (state h, c carried across
  consecutive pairs by the caller)  ->  FC  ->  translation (3, metres) + quaternion (4, w x y z).

Outputs are T_prev_curr: the pose of the current camera in the previous camera's optical frame.
The quaternion is normalised in the graph. Raw head outputs are scaled by T_SCALE_M and Q_SCALE so an
output of ~1 means a typical per-frame motion (a conditioning choice; it only rescales the last layer).

The LSTM is a hand-written single-step cell (one Linear on [x, h] -> 4 gates) so the exported graph is
plain MatMul / Sigmoid / Tanh and its state is two explicit graph inputs (h_in, c_in) and outputs
(h_out, c_out), which the runner carries from call to call.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

# Output conditioning: a raw head output of 1 is 5 cm of translation / a quaternion vector part of
# 0.01 (~1.15 deg). Typical per-frame motion of a slow indoor drone at 30 fps is 0.5-3 cm, 0.2-2 deg.
T_SCALE_M = 0.05
Q_SCALE = 0.01


@dataclass(frozen=True, slots=True)
class VoNetConfig:
    """Architecture hyper-parameters (saved in the checkpoint and the ONNX sidecar)."""

    in_channels: int = 8  # 2 frames x (RGB + inverse depth)
    height_px: int = 96
    width_px: int = 128
    widths: tuple[int, ...] = (24, 48, 64)  # one stride-2 stage each: 96x128 -> 12x16
    heads: int = 4
    spp_levels: tuple[int, ...] = (4, 2, 1)
    embed: int = 128  # FC between SPP and LSTM
    hidden: int = 128  # LSTM state size
    dropout: float = 0.2  # on the SPP embedding, training only (a pilot memorised its rooms)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @staticmethod
    def from_dict(d: dict[str, object]) -> VoNetConfig:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return VoNetConfig(**kw)  # type: ignore[arg-type]


class ResBlock(nn.Module):
    """Stride-2 basic residual block (conv3x3-BN-ReLU-conv3x3-BN + 1x1 stride-2 shortcut)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.short = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=2, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.short(x))


class ACMix(nn.Module):
    """Convolution + self-attention mixed with learned weights (after ACMix, Pan et al. CVPR 2022).

    Stage 1 (shared): 1x1 projections q, k, v (C channels each, `heads` heads).
    Attention path: multi-head self-attention over all H*W positions of the (small, 12x16) map, with a
    learned positional embedding added to q and k (global rather than ACMix's local window: the map
    has only 192 positions).
    Convolution path: the 3*heads projected maps of each head go through a 1x1 "fully connected" layer
    to k*k maps per head, then a grouped 3x3 convolution aggregates them (ACMix's shift-and-sum).
    Output: x + alpha * attention + beta * convolution, alpha and beta learned scalars (init 1).
    """

    def __init__(self, channels: int, heads: int, height: int, width: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels {channels} not divisible by heads {heads}")
        self.c, self.heads, self.dh = channels, heads, channels // heads
        self.qkv = nn.Conv2d(channels, 3 * channels, 1)
        self.pos = nn.Parameter(torch.zeros(1, channels, height, width))
        self.att_proj = nn.Conv2d(channels, channels, 1)
        k2 = 9
        # per head: 3 head_dim maps -> k*k head_dim maps (grouped 1x1 = per-head FC), then grouped 3x3.
        self.fc = nn.Conv2d(3 * channels, k2 * self.dh * heads // 4, 1, groups=heads)
        self.dep = nn.Conv2d(k2 * self.dh * heads // 4, channels, 3, padding=1, groups=heads)
        self.alpha = nn.Parameter(torch.ones(()))
        self.beta = nn.Parameter(torch.ones(()))
        self.norm = nn.BatchNorm2d(channels)
        nn.init.trunc_normal_(self.pos, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        qkv = self.qkv(x)
        q, k, v = qkv.split(c, dim=1)
        # attention path
        qa = (q + self.pos).reshape(b, self.heads, self.dh, h * w)
        ka = (k + self.pos).reshape(b, self.heads, self.dh, h * w)
        va = v.reshape(b, self.heads, self.dh, h * w)
        att = torch.softmax(qa.transpose(2, 3) @ ka / math.sqrt(self.dh), dim=-1)  # b, heads, hw, hw
        ya = (va @ att.transpose(2, 3)).reshape(b, c, h, w)
        ya = self.att_proj(ya)
        # convolution path: regroup channels so each group holds one head's q, k, v
        qkv_h = torch.cat(
            [
                q.reshape(b, self.heads, self.dh, h, w),
                k.reshape(b, self.heads, self.dh, h, w),
                v.reshape(b, self.heads, self.dh, h, w),
            ],
            dim=2,
        ).reshape(b, 3 * c, h, w)
        yc = self.dep(self.fc(qkv_h))
        return F.relu(self.norm(x + self.alpha * ya + self.beta * yc))


class SPP(nn.Module):
    """Spatial pyramid pooling: adaptive average pooling per level, flattened and concatenated."""

    def __init__(self, levels: tuple[int, ...], height: int, width: int) -> None:
        super().__init__()
        for n in levels:
            if height % n or width % n:
                raise ValueError(f"SPP level {n} does not divide the {height}x{width} map")
        self.levels = levels
        self.hw = (height, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = self.hw
        # avg_pool2d with explicit kernel = stride (the map size is fixed) exports as plain AveragePool
        parts = [F.avg_pool2d(x, (h // n, w // n)).flatten(1) for n in self.levels]
        return torch.cat(parts, dim=1)


class LSTMStep(nn.Module):
    """One LSTM step: gates = W [x, h] + b; i, f, g, o; c' = f c + i g; h' = o tanh(c')."""

    def __init__(self, n_in: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Linear(n_in + hidden, 4 * hidden)
        with torch.no_grad():  # forget-gate bias 1: remember by default early in training
            self.gates.bias[hidden : 2 * hidden].fill_(1.0)

    def forward(self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g = self.gates(torch.cat([x, h], dim=1))
        i, f, gg, o = g.split(self.hidden, dim=1)
        c2 = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
        h2 = torch.sigmoid(o) * torch.tanh(c2)
        return h2, c2


class VoNet(nn.Module):
    """forward(x 1x8xHxW, h, c) -> (t_m Bx3, q_wxyz Bx4 unit, h', c')."""

    def __init__(self, cfg: VoNetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or VoNetConfig()
        stages: list[nn.Module] = []
        c_prev = cfg.in_channels
        for c in cfg.widths:
            stages.append(ResBlock(c_prev, c))
            c_prev = c
        self.backbone = nn.Sequential(*stages)
        s = 2 ** len(cfg.widths)
        if cfg.height_px % s or cfg.width_px % s:
            raise ValueError(f"input {cfg.height_px}x{cfg.width_px} not divisible by stride {s}")
        fh, fw = cfg.height_px // s, cfg.width_px // s
        self.acmix = ACMix(c_prev, cfg.heads, fh, fw)
        self.spp = SPP(cfg.spp_levels, fh, fw)
        n_spp = c_prev * sum(n * n for n in cfg.spp_levels)
        self.embed = nn.Sequential(nn.Linear(n_spp, cfg.embed), nn.ReLU(), nn.Dropout(cfg.dropout))
        self.lstm = LSTMStep(cfg.embed, cfg.hidden)
        # head sees the LSTM output and the per-step embedding (a skip, so the current pair always
        # speaks directly and the recurrent path adds temporal context)
        self.head = nn.Linear(cfg.hidden + cfg.embed, 6)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()

    def init_state(self, batch: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.zeros(batch, self.cfg.hidden)
        return z, z.clone()

    def forward(
        self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.acmix(self.backbone(x))
        e = self.embed(self.spp(f))
        h2, c2 = self.lstm(e, h, c)
        raw = self.head(torch.cat([h2, e], dim=1))
        t_m = raw[:, 0:3] * T_SCALE_M
        # quaternion w x y z: identity plus a scaled vector part, normalised; w > 0 by construction
        # (per-frame rotations are far below 180 deg), so q and -q never both appear.
        qv = raw[:, 3:6] * Q_SCALE
        q = torch.cat([torch.ones_like(qv[:, :1]), qv], dim=1)
        q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True)
        return t_m, q, h2, c2


def pose_loss(
    t_m: torch.Tensor, q: torch.Tensor, t_true_m: torch.Tensor, q_true: torch.Tensor, beta: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean ||t - t*||_2 [m] + beta * mean min(||q - q*||, ||q + q*||); returns (loss, t term, q term).

    PoseNet-style: Euclidean norms (not squared) of the translation and the unit-quaternion
    difference. For small angles ||q - q*|| ~ angle_rad / 2, so beta = 3 weighs 1 deg of rotation
    error (0.0087) like 2.6 cm of translation error: heading error is what makes odometry drift
    (1 deg at 2 m range is 3.5 cm lateral), and per-frame translations are only 1-3 cm.
    """
    lt = torch.linalg.vector_norm(t_m - t_true_m, dim=-1).mean()
    dq = torch.minimum(
        torch.linalg.vector_norm(q - q_true, dim=-1), torch.linalg.vector_norm(q + q_true, dim=-1)
    )
    lq = dq.mean()
    return lt + beta * lq, lt, lq


def export_onnx(model: VoNet, path: str, opset: int = 17) -> None:
    """Static-shape export: inputs x (1x8xHxW), h_in, c_in (1 x hidden); outputs t_m, q_wxyz, h_out, c_out."""
    model = model.eval()
    cfg = model.cfg
    x = torch.zeros(1, cfg.in_channels, cfg.height_px, cfg.width_px)
    h, c = model.init_state(1)
    # TorchScript-based exporter (dynamo=False): produces a plain single-file graph of standard ops
    # that onnxruntime runs without extra functions; the model has no data-dependent control flow.
    with warnings.catch_warnings():
        # the legacy exporter's deprecation notice and tracer notes about constant shapes (static here)
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (x, h, c),
            path,
            dynamo=False,
            opset_version=opset,
            input_names=["x", "h_in", "c_in"],
            output_names=["t_m", "q_wxyz", "h_out", "c_out"],
            do_constant_folding=True,
        )


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
