"""Train the learned odometry networks (flightd/models/vo_net*.onnx) on rendered RGBD sequences, CPU only.

    nice -n 10 .venv/bin/python tools/train_vo_net.py --augment mbda+sliding   # -> vo_net.onnx + .json
    nice -n 10 .venv/bin/python tools/train_vo_net.py --augment none           # -> vo_net_noaug.onnx + .json
    .venv/bin/python tools/train_vo_net.py --steps 20 --out /tmp/x.onnx         # smoke run

Data (deterministic from --data-seed; the encoded training set is cached as .npz under --cache-dir):
--train-rooms (100) `flightd.vo.synth.RoomScene` rooms (seeds 1000+, size 5-10 x 4-8 x 2.6-3.6 m,
0-4 crates, 0-2 pillars) with --seqs-per-room (2) `random_trajectory` flights of --frames (30) at
30 fps each (0.2-1.2 m/s, yaw rate <= 0.6 rad/s), exposure gain 0.7-1.3, Kinect-like depth noise and
2 % dropouts; validation: --val-seqs (3) other rooms (seeds 9000+) x --val-frames (120). Frames are
rendered at 320 x 240 and encoded at the network's 96 x 128 input with
`flightd.vo.learned.preprocess_frame` (the function the runtime uses). Many short flights rather
than a few long ones: on 40 x 100-frame flights the net memorised each flight's velocity from its
appearance (train 0.9 cm vs held-out 2.6 cm, worse than predicting no motion).

Samples are index arrays into a sequence (k + 1 frames -> k pairs, label of each pair T_prev_curr =
inv(T_world_prev) T_world_curr):
- `--augment none`: consecutive frames, non-overlapping windows of --window frames (the raw data);
- `--augment mbda+sliding`: `flightd.vo.augment.mbda` deletes random runs of frames from each
  training sequence (paper III-A: fewer frames for the same path = higher speed, so consecutive
  samples of a sub-sequence are 1-4 frames apart), and `sliding_windows` cuts the original and the
  masked sequences into overlapping windows of 4-10 frames (paper Fig. 2). Each batch holds windows
  of one length (the LSTM unroll), drawn with probability proportional to how many there are.
Both arms get the same number of optimisation steps and batch size, so they differ only in data.
In both, each sample is also mirrored left-right and / or played backwards with probability 1/2
(--flip-reverse; labels transformed exactly), which breaks the appearance -> velocity shortcut.

Network and loss: tools/vo_net.py (VbPET-style: residual CNN, ACMix, SPP 4/2/1, LSTM, FC), loss
||t - t*|| + beta ||q - q*|| with beta = 3 (see `vo_net.pose_loss`; the paper gives no loss).
Optimiser: Adam, the paper's schedule shape (linear warm-up, then halving) compressed to --steps:
lr from lr/30 to --lr over the first 5 % of steps, halved at 40, 60, 80 % of them.

Validation (held-out rooms): the exported ONNX through `flightd.vo.learned.LearnedOdometry`, LSTM
state carried over each whole sequence exactly as in flight; per-pair |roll|, |pitch|, |yaw| (deg,
Z-Y-X of the error rotation expressed in the drone body FRD frame of the forward camera mount,
`poses.angle_errors_deg`, so yaw is the drone's heading) and translation
error (cm), on the native frame rate and on every second frame (2x speed). The sidecar stores those
numbers and the per-axis RMS errors as a fixed diagonal covariance for `RelativePose`.

Reproducible: --seed fixes torch and numpy; one thread; torch.use_deterministic_algorithms(True).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from flightd.vo import augment, synth  # noqa: E402
from flightd.vo.dataset import SEVEN_SCENES, Intrinsics, RgbdFrame  # noqa: E402
from flightd.vo.learned import (  # noqa: E402
    MODEL_AUG_PATH,
    MODEL_NOAUG_PATH,
    SIDECAR_FORMAT,
    LearnedOdometry,
    PreprocessSpec,
    preprocess_frame,
)
from flightd.vo.poses import angle_errors_deg, relative_pose, tq_from_pose  # noqa: E402
from tools.vo_net import VoNet, VoNetConfig, count_params, export_onnx, pose_loss  # noqa: E402

BETA = 3.0  # quaternion-distance weight in the loss (vo_net.pose_loss says why)
WINDOW_RANGE = (4, 10)  # sliding-window lengths, frames (3-9 LSTM steps)
SLIDE_STRIDE = 3  # frames between window starts
# MbDA: the paper masks sequences > 100 frames, 5-50 frames per round (5-50 %); ours are 30 frames
# long (many short flights: with 40 long ones a pilot memorised each flight's velocity from its look)
MBDA_MIN_LEN = 20
MBDA_DELETE = (3, 10)
MBDA_ROUNDS = 4
WEIGHT_DECAY = 4e-4  # the paper's "attenuation" (Table I)


@dataclass(frozen=True, slots=True)
class RenderedSet:
    """Rendered sequences: encoded frames S x N x 4 x H x W (float16), poses S x N x 4 x 4.

    `frames` keeps the raw RgbdFrames (validation only: it runs them through the runner).
    """

    x: np.ndarray
    T_world_cam: np.ndarray
    frames: list[list[RgbdFrame]] | None
    intrinsics: Intrinsics


# Kinect-like depth noise (sigma 1.5 mm at 1 m, growing with z^2) and 2 % dropouts in every frame
DEPTH_SIGMA_MM_AT_1M = 1.5
DEPTH_DROPOUT = 0.02


def _room(room_seed: int) -> synth.RoomScene:
    # room size and clutter vary with the seed too (6 fixed-size rooms were memorised in a pilot)
    rr = np.random.default_rng([room_seed, 99])
    size_m = (float(rr.uniform(5.0, 10.0)), float(rr.uniform(4.0, 8.0)), float(rr.uniform(2.6, 3.6)))
    return synth.RoomScene(
        room_seed, size_m, n_crates=int(rr.integers(0, 5)), n_pillars=int(rr.integers(0, 3))
    )


def _render_seq(
    scene: synth.RoomScene,
    noise_seed: int,
    n_frames: int,
    fps: float,
    intr: Intrinsics,
    rng: np.random.Generator,
) -> list[RgbdFrame]:
    poses = synth.random_trajectory(rng, n_frames, fps, scene=scene)
    gain = float(rng.uniform(0.7, 1.3))  # exposure differs between flights
    noise = synth.DepthNoise(
        seed=noise_seed, sigma_mm_at_1m=DEPTH_SIGMA_MM_AT_1M, invalid_fraction=DEPTH_DROPOUT
    )
    return list(synth.render_sequence(scene, poses, intr, gain=gain, depth_noise=noise))


def render_set(
    room_seeds: list[int],
    seqs_per_room: int,
    n_frames: int,
    fps: float,
    intr: Intrinsics,
    traj_seed: int,
    cache: Path | None,
    keep_frames: bool = False,
) -> RenderedSet:
    """Render `seqs_per_room` flights in each room (deterministic from the arguments) and encode them.

    Rendering is ~3 ms a frame at 320 x 240; the encoded set is cached in `cache` (.npz) when given.
    Frames are rendered at `intr` (larger than the network input, so the area resize anti-aliases
    the texture as a real camera's optics would) and encoded by `preprocess_frame`.
    """
    spec = PreprocessSpec()
    if cache is not None and cache.is_file() and not keep_frames:
        z = np.load(cache)
        return RenderedSet(z["x"], z["T_world_cam"], None, intr)
    s_n = len(room_seeds) * seqs_per_room
    x = np.empty((s_n, n_frames, 4, spec.height_px, spec.width_px), np.float16)
    poses = np.empty((s_n, n_frames, 4, 4))
    kept: list[list[RgbdFrame]] = []
    k = 0
    for seed in tqdm(room_seeds, desc="render", leave=False):
        scene = _room(seed)
        for r in range(seqs_per_room):
            frames = _render_seq(
                scene, seed * 100 + r, n_frames, fps, intr, np.random.default_rng([traj_seed, k])
            )
            for j, f in enumerate(frames):
                x[k, j] = preprocess_frame(f.color, f.depth_mm, spec)
                poses[k, j] = f.T_world_cam
            if keep_frames:
                kept.append(frames)
            k += 1
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, x=x, T_world_cam=poses)
    return RenderedSet(x, poses, kept if keep_frames else None, intr)


def pair_labels(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t (K x 3, m) and q (K x 4, wxyz) of T_prev_curr for consecutive poses of a K+1 sequence."""
    ts, qs = [], []
    for a, b in itertools.pairwise(T_world_cam):
        t, q = tq_from_pose(relative_pose(a, b))
        ts.append(t)
        qs.append(q)
    return np.asarray(ts, np.float32), np.asarray(qs, np.float32)


def build_samples(
    n_seq: int, n_frames: int, mode: str, window: int, rng: np.random.Generator
) -> dict[int, list[tuple[int, np.ndarray]]]:
    """(sequence, frame-index array) samples grouped by window length."""
    groups: dict[int, list[tuple[int, np.ndarray]]] = {}

    def add(s: int, idx: np.ndarray) -> None:
        groups.setdefault(len(idx), []).append((s, np.asarray(idx, np.int64)))

    for s in range(n_seq):
        if mode == "none":
            for start in range(0, n_frames - window + 1, window - 1):
                add(s, np.arange(start, start + window))
            continue
        # cumulative rounds of deleted runs of 1-3 frames: ever faster copies, gaps of 1 to ~4 frames
        masked = augment.mbda(
            n_frames,
            rng,
            min_len=MBDA_MIN_LEN,
            delete_range=MBDA_DELETE,
            rounds=MBDA_ROUNDS,
            run_length_range=(1, 3),
            cumulative=True,
        )
        for base in [np.arange(n_frames), *masked]:
            wins = augment.sliding_windows(
                len(base), window_range=WINDOW_RANGE, stride=SLIDE_STRIDE, rng=rng, per_window_size=True
            )
            for w in wins:
                add(s, base[np.asarray(w)])
    return groups


def lr_at(step: int, steps: int, lr: float) -> float:
    warm = max(1, steps // 20)
    if step < warm:
        return lr / 30 + (lr - lr / 30) * step / warm
    halvings = sum(step >= f * steps for f in (0.4, 0.6, 0.8))
    return lr * 0.5**halvings


def train(args: argparse.Namespace, data: RenderedSet) -> tuple[VoNet, dict[str, Any]]:
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    n_seq, n_frames = data.T_world_cam.shape[:2]
    groups = build_samples(n_seq, n_frames, args.augment, args.window, rng)
    lengths = sorted(groups)
    weights = np.array([len(groups[k]) for k in lengths], np.float64)
    weights /= weights.sum()
    n_samples = sum(len(v) for v in groups.values())
    n_pairs = sum((k - 1) * len(v) for k, v in groups.items())
    print(f"{args.augment}: {n_samples} samples, {n_pairs} pairs, window lengths {lengths}")

    # labels for every (sequence, i, j) pair used, computed on the fly from poses (cheap)
    model = VoNet(VoNetConfig())
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=WEIGHT_DECAY)
    x_all = torch.from_numpy(data.x)  # float16, converted per batch
    log_every = max(1, args.steps // 20)
    hist: list[dict[str, float]] = []
    run_l, run_t, run_q = 0.0, 0.0, 0.0
    t0 = time.perf_counter()
    model.train()
    bar = tqdm(range(args.steps), desc=f"train {args.augment}", mininterval=5.0)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.lr)
        length = lengths[int(rng.choice(len(lengths), p=weights))]
        pool = groups[length]
        picks = rng.integers(0, len(pool), args.batch)
        seqs = np.array([pool[i][0] for i in picks])
        idx = np.stack([pool[i][1] for i in picks])  # B x length
        if args.flip_reverse:
            # time reversal: the same frames backwards (labels follow from the reversed poses)
            rev = rng.random(args.batch) < 0.5
            idx[rev] = idx[rev, ::-1]
        frames = x_all[torch.from_numpy(seqs)[:, None], torch.from_numpy(idx)].float()  # B x L x 4 x H x W
        T = data.T_world_cam[seqs[:, None], idx]  # B x L x 4 x 4
        lab = [pair_labels(T[b]) for b in range(args.batch)]
        t_true = torch.from_numpy(np.stack([a for a, _ in lab]))  # B x L-1 x 3
        q_true = torch.from_numpy(np.stack([b for _, b in lab]))
        if args.flip_reverse:
            # left-right mirror (x -> -x, cx is the image centre): t' = (-tx, ty, tz), q' = (w, x, -y, -z)
            flip = torch.from_numpy(rng.random(args.batch) < 0.5)
            frames[flip] = frames[flip].flip(-1)
            t_true[flip, :, 0] *= -1
            q_true[flip, :, 2:] *= -1
        h, c = model.init_state(args.batch)
        loss = torch.zeros(())
        lt_sum = torch.zeros(())
        lq_sum = torch.zeros(())
        for k in range(length - 1):
            x = torch.cat([frames[:, k], frames[:, k + 1]], dim=1)
            t_m, q, h, c = model(x, h, c)
            lk, lt, lq = pose_loss(t_m, q, t_true[:, k], q_true[:, k], BETA)
            loss = loss + lk
            lt_sum = lt_sum + lt
            lq_sum = lq_sum + lq
        loss = loss / (length - 1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        run_l += loss.item()
        run_t += lt_sum.item() / (length - 1)
        run_q += lq_sum.item() / (length - 1)
        if (step + 1) % log_every == 0:
            n = log_every
            rec = {
                "step": step + 1,
                "loss": run_l / n,
                "t_err_cm": 100 * run_t / n,
                "rot_err_deg": math.degrees(2 * run_q / n),
                "lr": lr_at(step, args.steps, args.lr),
            }
            hist.append(rec)
            bar.set_postfix(
                loss=f"{rec['loss']:.4f}", t_cm=f"{rec['t_err_cm']:.2f}", r_deg=f"{rec['rot_err_deg']:.2f}"
            )
            run_l = run_t = run_q = 0.0
    wall_s = time.perf_counter() - t0
    epochs = args.steps * args.batch / n_samples
    info = {"wall_s": wall_s, "epochs": epochs, "n_samples": n_samples, "n_pairs": n_pairs, "history": hist}
    return model.eval(), info


def _rotvec_err(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """δθ with R_true = exp([δθ]x) R_est (RelativePose's covariance convention), radians."""
    r, _ = cv2.Rodrigues(T_true[:3, :3] @ T_est[:3, :3].T)
    return r.ravel()


def evaluate(onnx_path: Path, data: RenderedSet, step: int) -> dict[str, Any]:
    """Run the runner over each validation sequence (every `step`-th frame), LSTM state carried."""
    odo = LearnedOdometry(onnx_path, intra_op_num_threads=1)
    T_bc = synth.T_body_cam_forward()
    T_cb = np.linalg.inv(T_bc)
    rpy, rpy0, t_err, dt, dr, ms = [], [], [], [], [], []
    s_n, n = data.T_world_cam.shape[:2]
    for s in range(s_n):
        odo.reset()
        idx = range(0, n, step)
        assert data.frames is not None
        frames = [data.frames[s][j] for j in idx]
        for a, b in itertools.pairwise(frames):
            t0 = time.perf_counter()
            rp = odo.estimate(a, b, data.intrinsics)
            ms.append(1e3 * (time.perf_counter() - t0))
            T_true = relative_pose(a.T_world_cam, b.T_world_cam)
            # drone roll / pitch / yaw: the error rotation seen in the body FRD frame
            rpy.append(angle_errors_deg(T_bc @ rp.T_prev_curr @ T_cb, T_bc @ T_true @ T_cb))
            rpy0.append(angle_errors_deg(np.eye(4), T_bc @ T_true @ T_cb))  # "no motion" baseline
            d = rp.T_prev_curr[:3, 3] - T_true[:3, 3]
            dt.append(d)
            t_err.append(float(np.linalg.norm(d)))
            dr.append(_rotvec_err(rp.T_prev_curr, T_true))
    rpy_a, rpy0_a = np.asarray(rpy), np.asarray(rpy0)
    truth_t = [
        float(np.linalg.norm(relative_pose(data.T_world_cam[s, j], data.T_world_cam[s, j + step])[:3, 3]))
        for s in range(s_n)
        for j in range(0, n - step, step)
    ]
    return {
        "frame_step": step,
        "pairs": len(t_err),
        "roll_deg_mae": float(rpy_a[:, 0].mean()),
        "pitch_deg_mae": float(rpy_a[:, 1].mean()),
        "yaw_deg_mae": float(rpy_a[:, 2].mean()),
        "identity_rpy_deg_mae": rpy0_a.mean(axis=0).tolist(),
        "t_err_cm_mean": 100 * float(np.mean(t_err)),
        "t_err_cm_median": 100 * float(np.median(t_err)),
        "t_true_cm_mean": 100 * float(np.mean(truth_t)),
        "t_rms_m_xyz": np.sqrt(np.mean(np.square(dt), axis=0)).tolist(),
        "rotvec_rms_rad_xyz": np.sqrt(np.mean(np.square(dr), axis=0)).tolist(),
        "runner_ms_per_pair_median": float(np.median(ms)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--augment", choices=("mbda+sliding", "none"), default="mbda+sliding")
    ap.add_argument("--seed", type=int, default=0, help="torch / numpy seed for sampling and init")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of rooms and trajectories")
    ap.add_argument("--train-rooms", type=int, default=100)
    ap.add_argument("--seqs-per-room", type=int, default=2)
    ap.add_argument("--val-seqs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=30, help="frames per training sequence")
    ap.add_argument(
        "--flip-reverse",
        type=int,
        default=1,
        help="1: random mirror and time reversal of samples (both arms)",
    )
    ap.add_argument("--val-frames", type=int, default=120)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--render-width", type=int, default=320, help="render width, px (height = 3/4)")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--window", type=int, default=7, help="window length, frames, for --augment none")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--cache-dir", type=Path, default=_ROOT / "out" / "vo_data")
    ap.add_argument("--out", type=Path, default=None, help="ONNX path (default by --augment)")
    args = ap.parse_args(argv)

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    out = args.out or (MODEL_AUG_PATH if args.augment != "none" else MODEL_NOAUG_PATH)
    intr = SEVEN_SCENES.scaled(args.render_width / SEVEN_SCENES.width)
    tag = f"seed{args.data_seed}_w{args.render_width}_fps{args.fps:g}"
    t_r = time.perf_counter()
    train_set = render_set(
        [1000 + i for i in range(args.train_rooms)],
        args.seqs_per_room,
        args.frames,
        args.fps,
        intr,
        args.data_seed,
        args.cache_dir / f"train_{tag}_{args.train_rooms}x{args.seqs_per_room}x{args.frames}.npz",
    )
    val_set = render_set(
        [9000 + i for i in range(args.val_seqs)],
        1,
        args.val_frames,
        args.fps,
        intr,
        args.data_seed + 77,
        None,
        keep_frames=True,
    )
    print(
        f"data: train {train_set.x.shape[:2]}, val {val_set.x.shape[:2]} ({time.perf_counter() - t_r:.0f} s)"
    )

    model, info = train(args, train_set)
    out.parent.mkdir(parents=True, exist_ok=True)
    export_onnx(model, str(out))
    name = "learned" if args.augment != "none" else "learned_no_aug"
    spec = PreprocessSpec()
    meta: dict[str, Any] = {
        "format": SIDECAR_FORMAT,
        "name": name,
        "hidden": model.cfg.hidden,
        "preprocess": spec.to_dict(),
        "frames": "T_prev_curr: pose of the current camera in the previous camera optical frame, m",
        "intrinsics_norm": {
            "fx_over_width": intr.fx / intr.width,
            "fy_over_height": intr.fy / intr.height,
            "cx_over_width": (intr.cx + 0.5) / intr.width,
            "cy_over_height": (intr.cy + 0.5) / intr.height,
        },
        "net": model.cfg.to_dict(),
        "params": count_params(model),
        "train": {
            "seed": args.seed,
            "data_seed": args.data_seed,
            "augment": args.augment,
            "steps": args.steps,
            "batch": args.batch,
            "lr": args.lr,
            "beta": BETA,
            "epochs": round(info["epochs"], 2),
            "samples": info["n_samples"],
            "pairs": info["n_pairs"],
            "train_rooms": args.train_rooms,
            "seqs_per_room": args.seqs_per_room,
            "flip_reverse": bool(args.flip_reverse),
            "frames": args.frames,
            "fps": args.fps,
            "render_wh": [intr.width, intr.height],
            "wall_s": round(info["wall_s"], 1),
            "final": info["history"][-1] if info["history"] else None,
        },
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")  # evaluate() needs a sidecar
    val = {f"step{k}": evaluate(out, val_set, k) for k in (1, 2)}
    v1 = val["step1"]
    meta["val"] = val
    meta["covariance_6x6_diag"] = [float(v) ** 2 for v in (*v1["t_rms_m_xyz"], *v1["rotvec_rms_rad_xyz"])]
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, {count_params(model)} params) + sidecar")
    print(f"training wall time {info['wall_s']:.0f} s, {info['epochs']:.1f} epochs")
    for k, v in val.items():
        print(
            f"val {k}: roll/pitch/yaw MAE {v['roll_deg_mae']:.3f} / {v['pitch_deg_mae']:.3f} / "
            f"{v['yaw_deg_mae']:.3f} deg, translation err {v['t_err_cm_mean']:.2f} cm mean "
            f"(no-motion baseline {v['t_true_cm_mean']:.2f} cm, "
            f"{' / '.join(f'{a:.3f}' for a in v['identity_rpy_deg_mae'])} deg), runner {v['runner_ms_per_pair_median']:.1f} ms/pair"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
