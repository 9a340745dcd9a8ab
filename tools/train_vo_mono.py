#!/usr/bin/env python3
"""Train a monocular (RGB only) odometry network and export it to ONNX for flightd.vo.mono.

    python tools/train_vo_mono.py --arch vbpet  --out flightd/models/vo_vbpet_mono.onnx
    python tools/train_vo_mono.py --arch deepvo --out flightd/models/vo_deepvo_mono.onnx
    python tools/train_vo_mono.py --arch vbpet --augment none --seed 1 --no-export --json
    python tools/train_vo_mono.py --sweep 0,1,2 --steps 150 --json   # augmentation on/off x seeds

Architectures (same stem, same LSTM cell, same head):
- vbpet: conv stem + residual blocks, an ACMix-style block (1x1 q/k/v projections shared by a
  multi-head self-attention branch and a depthwise-convolution branch, mixed by learned scalars,
  residual), 4/2/1 spatial pyramid average pooling (21 cells x C), FC, LSTM cell, head.
- deepvo: conv stem + residual blocks, the feature map flattened, FC, LSTM cell, head (DeepVO:
  CNN + LSTM, no attention, no pyramid pooling).

Data (rendered once per setting, cached under --cache): flightd.vo.synth rooms 1000+ (training)
and 9000+ (validation), one 121-frame flight per room at 15 fps (every second frame of a 30 fps
camera; the flight-level evaluation runs at 7.5 fps), 320x240 frames resized by
flightd.vo.mono.preprocess_rgb. Samples are 9-frame index arrays (8 pairs, the LSTM's training
horizon):
- augment none: consecutive disjoint windows of the flight.
- augment mbda+sliding: sliding windows with stride 2 plus windows over 5 MbDA sub-sequences
  (flightd.vo.augment: deleted frames, faster apparent motion), the paper's two augmentations.
  Same number of optimiser steps either way.
Deterministic under --seed (one thread). Keep to a few minutes of CPU: defaults ~3-5 min.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from flightd.vo.augment import mbda, sliding_windows  # noqa: E402
from flightd.vo.dataset import SEVEN_SCENES  # noqa: E402
from flightd.vo.mono import SIDECAR_FORMAT, MonoSpec, preprocess_rgb  # noqa: E402
from flightd.vo.poses import relative_pose  # noqa: E402
from flightd.vo.synth import RoomScene, random_trajectory  # noqa: E402
from flightd.vo.ukf import log_so3  # noqa: E402

SEQ_FRAMES = 121
WINDOW = 9
FPS = 15.0
T_SCALE = 10.0  # network outputs are divided by these: targets of order 1 inside the graph
R_SCALE = 30.0


# -- model ------------------------------------------------------------------------------------


class ConvBN(nn.Sequential):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.a = ConvBN(cin, cout, stride)
        self.b = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.b(self.a(x)) + self.skip(x))


class ACMix(nn.Module):
    """Convolution and self-attention over shared q/k/v projections, mixed by learned weights."""

    def __init__(self, c: int, h: int, w: int, heads: int = 4) -> None:
        super().__init__()
        self.heads = heads
        self.pos = nn.Parameter(torch.zeros(1, c, h, w))
        self.q = nn.Conv2d(c, c, 1)
        self.k = nn.Conv2d(c, c, 1)
        self.v = nn.Conv2d(c, c, 1)
        self.conv = nn.Conv2d(3 * c, c, 3, 1, 1, groups=c)  # the convolution path reuses q, k, v
        self.proj = nn.Conv2d(c, c, 1)
        self.alpha = nn.Parameter(torch.tensor(1.0))
        self.beta = nn.Parameter(torch.tensor(1.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        xp = x + self.pos
        q, k, v = self.q(xp), self.k(xp), self.v(x)
        d = c // self.heads
        qh = q.reshape(b, self.heads, d, h * w).transpose(2, 3)
        kh = k.reshape(b, self.heads, d, h * w)
        vh = v.reshape(b, self.heads, d, h * w).transpose(2, 3)
        att = torch.softmax(qh @ kh / math.sqrt(d), dim=-1)
        attn = (att @ vh).transpose(2, 3).reshape(b, c, h, w)
        conv = self.conv(torch.cat([q, k, v], dim=1))
        return x + self.proj(self.alpha * attn + self.beta * conv)


class SPP(nn.Module):
    def __init__(self, levels: tuple[int, ...] = (4, 2, 1)) -> None:
        super().__init__()
        self.levels = levels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        out = []
        for n in self.levels:  # fixed input size: plain average pooling with exact kernels
            out.append(nn.functional.avg_pool2d(x, (h // n, w // n)).reshape(b, -1))
        return torch.cat(out, dim=1)


class MonoNet(nn.Module):
    def __init__(self, arch: str, spec: MonoSpec, hidden: int = 128) -> None:
        super().__init__()
        self.arch = arch
        self.hidden = hidden
        self.stem = nn.Sequential(
            ConvBN(6, 16, 2), ResBlock(16, 32, 2), ResBlock(32, 64, 2), ResBlock(64, 64, 1)
        )
        h, w = spec.height_px // 8, spec.width_px // 8
        if arch == "vbpet":
            self.mid: nn.Module = nn.Sequential(ACMix(64, h, w), SPP((4, 2, 1)))
            feat = 64 * 21
        elif arch == "deepvo":
            self.mid = nn.Flatten()
            feat = 64 * h * w
        else:
            raise ValueError(f"unknown arch {arch!r}")
        self.fc = nn.Sequential(nn.Linear(feat, hidden), nn.ReLU())
        self.cell = nn.LSTMCell(hidden, hidden)
        self.head = nn.Linear(hidden, 6)

    def step(
        self, x: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        f = self.fc(self.mid(self.stem(x)))
        h, c = self.cell(f, hc)
        return self.head(h), (h, c)


class Exported(nn.Module):
    """One step with metric outputs, for ONNX: (x, h, c) -> (t_m, rotvec, h, c)."""

    def __init__(self, net: MonoNet) -> None:
        super().__init__()
        self.net = net

    def forward(
        self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        y, (h2, c2) = self.net.step(x, (h, c))
        return y[:, :3] / T_SCALE, y[:, 3:] / R_SCALE, h2, c2


# -- data -------------------------------------------------------------------------------------


def render_rooms(seeds: list[int], spec: MonoSpec, cache: Path) -> tuple[np.ndarray, np.ndarray]:
    """(R, F, 3, H, W) float16 encoded frames and (R, F, 4, 4) T_world_cam, cached on disk."""
    key = hashlib.sha1(json.dumps([seeds, spec.to_dict(), SEQ_FRAMES, FPS]).encode()).hexdigest()[:12]
    path = cache / f"vo_mono_{key}.npz"
    if path.is_file():
        d = np.load(path)
        return d["x"], d["poses"]
    intr = SEVEN_SCENES.scaled(0.5)
    xs, ps = [], []
    for i, s in enumerate(seeds):
        scene = RoomScene(s, size_m=(8.0, 6.0, 3.0))
        poses = random_trajectory(np.random.default_rng([s, 5]), SEQ_FRAMES, FPS, scene=scene)
        frames = [preprocess_rgb(scene.render(T, intr)[0], spec) for T in poses]
        xs.append(np.stack(frames).astype(np.float16))
        ps.append(poses)
        print(f"rendered room {i + 1}/{len(seeds)}", file=sys.stderr)
    x, p = np.stack(xs), np.stack(ps)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, x=x, poses=p)
    return x, p


def windows_for(augment: str, rng: np.random.Generator) -> list[np.ndarray]:
    if augment == "none":
        return sliding_windows(SEQ_FRAMES, window_range=(WINDOW, WINDOW), stride=WINDOW - 1)
    out = sliding_windows(SEQ_FRAMES, window_range=(WINDOW, WINDOW), stride=2)
    for sub in mbda(SEQ_FRAMES, rng, rounds=5, delete_range=(5, 30)):
        for w in sliding_windows(len(sub), window_range=(WINDOW, WINDOW), stride=WINDOW - 1):
            out.append(sub[w])
    return out


def targets(poses: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(len(idx) - 1, 6) translation and rotation vector of each consecutive pair."""
    out = np.empty((len(idx) - 1, 6))
    for j in range(len(idx) - 1):
        T = relative_pose(poses[idx[j]], poses[idx[j + 1]])
        out[j, :3] = T[:3, 3]
        out[j, 3:] = log_so3(T[:3, :3])
    return out


def batch(
    x: np.ndarray, poses: np.ndarray, samples: list[tuple[int, np.ndarray]]
) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = [], []
    for r, idx in samples:
        f = x[r, idx].astype(np.float32)  # (L+1, 3, H, W)
        xs.append(np.concatenate([f[:-1], f[1:]], axis=1))  # (L, 6, H, W)
        ys.append(targets(poses[r], idx))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys)).float()


def run_seq(net: MonoNet, xb: torch.Tensor) -> torch.Tensor:
    b, n = xb.shape[:2]
    h = torch.zeros(b, net.hidden)
    c = torch.zeros(b, net.hidden)
    out = []
    for j in range(n):
        y, (h, c) = net.step(xb[:, j], (h, c))
        out.append(y)
    return torch.stack(out, dim=1)


def scaled(y: torch.Tensor) -> torch.Tensor:
    return torch.cat([y[..., :3] * T_SCALE, y[..., 3:] * R_SCALE], dim=-1)


def evaluate(
    net: MonoNet, x: np.ndarray, poses: np.ndarray, samples: list[tuple[int, np.ndarray]]
) -> dict[str, Any]:
    """Per-pair errors and the attitude integrated over each 8-pair window (degrees)."""
    net.eval()
    res_t, res_r, integ = [], [], []
    with torch.no_grad():
        for i in range(0, len(samples), 16):
            xb, yb = batch(x, poses, samples[i : i + 16])
            y = run_seq(net, xb)
            pred = torch.cat([y[..., :3] / T_SCALE, y[..., 3:] / R_SCALE], dim=-1).numpy()
            tgt = yb.numpy()
            res_t.append((pred[..., :3] - tgt[..., :3]).reshape(-1, 3))
            res_r.append((pred[..., 3:] - tgt[..., 3:]).reshape(-1, 3))
            for b in range(len(pred)):
                R_est = np.eye(3)
                R_true = np.eye(3)
                for j in range(pred.shape[1]):
                    R_est = R_est @ _exp(pred[b, j, 3:])
                    R_true = R_true @ _exp(tgt[b, j, 3:])
                integ.append(math.degrees(float(np.linalg.norm(log_so3(R_true.T @ R_est)))))
    net.train()
    rt, rr = np.concatenate(res_t), np.concatenate(res_r)
    return {
        "pairs": len(rt),
        "t_err_cm_mean": float(np.mean(np.linalg.norm(rt, axis=1)) * 100),
        "rot_err_deg_mean": float(np.degrees(np.mean(np.linalg.norm(rr, axis=1)))),
        "window_rot_err_deg_mean": float(np.mean(integ)),
        "covariance_6x6_diag": [float(v) for v in np.concatenate([np.var(rt, axis=0), np.var(rr, axis=0)])],
    }


def _exp(rv: np.ndarray) -> np.ndarray:
    from flightd.vo.ukf import exp_so3

    return exp_so3(np.asarray(rv, np.float64))


# -- main -------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", choices=("vbpet", "deepvo"), default="vbpet")
    ap.add_argument("--augment", choices=("none", "mbda+sliding"), default="mbda+sliding")
    ap.add_argument("--seed", type=int, default=0, help="initialisation and sample order")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--train-rooms", type=int, default=40)
    ap.add_argument("--val-rooms", type=int, default=8)
    ap.add_argument("--cache", type=Path, default=Path("out/vo_mono_cache"))
    ap.add_argument("--out", type=Path, help="ONNX path (sidecar .json beside it)")
    ap.add_argument("--no-export", action="store_true")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ap.add_argument(
        "--sweep",
        help="comma-separated seeds: train with and without augmentation for each (no export) and "
        "report held-out error and train/held-out gap, mean and spread over the seeds",
    )
    return ap.parse_args(argv)


def sweep(args: argparse.Namespace) -> dict[str, Any]:
    seeds = [int(s) for s in args.sweep.split(",")]
    runs: dict[str, list[dict[str, Any]]] = {"none": [], "mbda+sliding": []}
    for seed in seeds:
        for aug in runs:
            a = argparse.Namespace(**{**vars(args), "seed": seed, "augment": aug, "no_export": True})
            r = train(a)
            runs[aug].append(r)
            print(f"sweep: {aug} seed {seed}: val {r['val']['rot_err_deg_mean']:.3f} deg", file=sys.stderr)
    keys = {
        "val_rot_err_deg": lambda r: r["val"]["rot_err_deg_mean"],
        "val_window_rot_err_deg": lambda r: r["val"]["window_rot_err_deg_mean"],
        "val_t_err_cm": lambda r: r["val"]["t_err_cm_mean"],
        "train_rot_err_deg": lambda r: r["train_subset"]["rot_err_deg_mean"],
        "gap_rot_err_deg": lambda r: r["gap_rot_err_deg"],
        "gap_window_rot_err_deg": lambda r: r["gap_window_rot_err_deg"],
    }
    summary = {
        aug: {
            k: {
                "mean": float(np.mean([f(r) for r in rs])),
                "std": float(np.std([f(r) for r in rs])),
                "per_seed": [float(f(r)) for r in rs],
            }
            for k, f in keys.items()
        }
        | {"train_samples": rs[0]["train_samples"]}
        for aug, rs in runs.items()
    }
    return {"arch": args.arch, "seeds": seeds, "steps": args.steps, "batch": args.batch, "summary": summary}


def train(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    spec = MonoSpec()
    xt, pt = render_rooms([1000 + i for i in range(args.train_rooms)], spec, args.cache)
    xv, pv = render_rooms([9000 + i for i in range(args.val_rooms)], spec, args.cache)
    train_samples = [(r, w) for r in range(len(xt)) for w in windows_for(args.augment, rng)]
    val_samples = [(r, w) for r in range(len(xv)) for w in windows_for("none", rng)]
    train_eval = [train_samples[i] for i in rng.permutation(len(train_samples))[: len(val_samples)]]
    net = MonoNet(args.arch, spec)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.steps, pct_start=0.15)
    w_loss = torch.tensor([1.0, 1.0, 1.0, 3.0, 3.0, 3.0])  # the attitude is what is scored
    t0 = time.perf_counter()
    order = rng.permutation(len(train_samples))
    pos = 0
    loss_hist = []
    for step in range(args.steps):
        if pos + args.batch > len(order):
            order = rng.permutation(len(train_samples))
            pos = 0
        sel = [train_samples[i] for i in order[pos : pos + args.batch]]
        pos += args.batch
        xb, yb = batch(xt, pt, sel)
        y = run_seq(net, xb)
        loss = (nn.functional.smooth_l1_loss(y, scaled(yb), reduction="none", beta=0.5) * w_loss).mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        loss_hist.append(loss.item())
        if (step + 1) % 50 == 0:
            print(f"step {step + 1} loss {np.mean(loss_hist[-50:]):.4f}", file=sys.stderr)
    wall = time.perf_counter() - t0
    val = evaluate(net, xv, pv, val_samples)
    tr = evaluate(net, xt, pt, train_eval)
    res: dict[str, Any] = {
        "arch": args.arch,
        "augment": args.augment,
        "seed": args.seed,
        "steps": args.steps,
        "batch": args.batch,
        "train_samples": len(train_samples),
        "train_rooms": args.train_rooms,
        "val_rooms": args.val_rooms,
        "params": sum(p.numel() for p in net.parameters()),
        "train_wall_s": round(wall, 1),
        "final_loss": float(np.mean(loss_hist[-50:])),
        "val": val,
        "train_subset": tr,
        "gap_rot_err_deg": val["rot_err_deg_mean"] - tr["rot_err_deg_mean"],
        "gap_window_rot_err_deg": val["window_rot_err_deg_mean"] - tr["window_rot_err_deg_mean"],
    }
    if not args.no_export:
        out = args.out or REPO / "flightd" / "models" / f"vo_{args.arch}_mono.onnx"
        export(net, spec, out, res)
        res["onnx"] = str(out)
        res["onnx_bytes"] = out.stat().st_size
    return res


def export(net: MonoNet, spec: MonoSpec, out: Path, info: dict[str, Any]) -> None:
    net.eval()
    m = Exported(net).eval()  # export restores the mode it finds: keep it eval
    x = torch.zeros(1, 6, spec.height_px, spec.width_px)
    h = torch.zeros(1, net.hidden)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        m,
        (x, h, h.clone()),
        str(out),
        input_names=["x", "h_in", "c_in"],
        output_names=["t_m", "rotvec", "h_out", "c_out"],
        opset_version=17,
        dynamo=False,
    )
    meta = {
        "format": SIDECAR_FORMAT,
        "name": f"{net.arch}_mono",
        "hidden": net.hidden,
        "preprocess": spec.to_dict(),
        "inputs": "x: [prev RGB, curr RGB] encoded by flightd.vo.mono.preprocess_rgb, 1 x 6 x H x W",
        "frames": "T_prev_curr: camera optical frame, translation m, rotation vector rad",
        "fps_trained": FPS,
        "covariance_6x6_diag": info["val"]["covariance_6x6_diag"],
        "train": {k: v for k, v in info.items() if k not in ("val", "train_subset")},
        "val": info["val"],
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.sweep:
        res = sweep(args)
        print(json.dumps(res) if args.json else json.dumps(res["summary"], indent=1))
        return 0
    res = train(args)
    if args.json:
        print(json.dumps(res))
    else:
        v = res["val"]
        print(
            f"{res['arch']} ({res['augment']}, seed {res['seed']}): val rot {v['rot_err_deg_mean']:.3f} deg/pair, "
            f"8-pair window {v['window_rot_err_deg_mean']:.3f} deg, t {v['t_err_cm_mean']:.2f} cm; "
            f"gap {res['gap_rot_err_deg']:+.3f} deg; {res['train_wall_s']} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
