"""Diagnostic: how precisely a checkpoint's vision encoder localises the block, in millimetres.

The privileged-state check (``diag_state_bc.py --position-noise``) says how precise perception must be:
the PutBackBlock memory MLP keeps 68% success with 5 mm of noise on the object positions and 12% with
10 mm. This script measures what a camera policy's encoder delivers, on the same scale: it renders
noisy-expert episodes at the checkpoint's image size (training collection seed 0 to fit, held-out seed
1000 to score), runs the frozen vision encoder on both views of every frame, fits an MLP probe from the
patch tokens to the block position (privileged state; in training data only as a scene label), and
reports the held-out error per coordinate (RMS, the counterpart of the noise std) and of the xy distance.
A checkpoint trained with ``stage.scene_weight`` also gets a row for its own scene read-out (no probe),
and with ``--closed-loop`` that read-out drives the MLP too (``--readout-only``: no probes at all).

Two controls run beside each checkpoint: the same architecture untrained (what training the encoder
added), and the mean position of the fitting frames (what knowing nothing gives).

``--closed-loop N`` then puts that perception in the loop: the privileged-state memory MLP of
``diag_state_bc.py`` (fitted on ``--state-demos`` state-mode demonstrations, 64 as there) drives the arm
on N held-out episodes, rendered, with the block position it reads replaced at every step by the probe's
estimate from the two camera views (everything else it reads stays privileged, the recorded progress
included). Beside it, the same MLP on the true position. If the camera estimate keeps most of the
success, the encoder sees precisely enough and what the camera policy lacks is in learning the rest from
the demonstrations; if it loses most of it, perception caps the task whatever the memory.

Usage: python scripts/diag_probe.py CHECKPOINT [CHECKPOINT ...] [--task PutBackBlock-v1]
       [--fit-episodes 12] [--test-episodes 6] [--steps 2000] [--closed-loop 50] [--readout-only]
       [--json OUT]
"""
import argparse
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import MLP

from nativemem_rl.checkpoint import load_checkpoint
from nativemem_rl.collectors.policies import make_policy
from nativemem_rl.config import VIEWS
from nativemem_rl.envs.privileged import scene_label_slice
from nativemem_rl.evaluation import HELDOUT_SEED, StepPolicy, run_episodes
from nativemem_rl.policy import NativeMemPolicy

sys.path.insert(0, str(Path(__file__).resolve().parent))
import diag_state_bc  # noqa: E402  (the sibling script: its demonstrations, fit and state policy)

TARGET = "block_pos"
TRAIN_SEED = 0


def render_frames(task: str, episodes: int, seed: int, image_size: int, progress: bool):
    """-> (images {view: [N, 3, H, W] uint8}, block positions [N, 3] m, where the block sits in the scene
    labels) of noisy-expert episodes."""
    behaviour = StepPolicy(make_policy("expert", task, None, seed=seed, noise_std=0.05))
    _, trajectories, _ = run_episodes(task, behaviour, episodes=episodes, num_envs=2, seed=seed,
                                      image_size=image_size, keep=episodes, progress=progress)
    images = {v: torch.cat([t.get(("observation", v)) for t in trajectories]) for v in VIEWS}
    target = torch.cat([t.get(("privileged", TARGET)).reshape(-1, 3) for t in trajectories]).float()
    return images, target, scene_label_slice(trajectories[0].get("privileged"), TARGET)


@torch.no_grad()
def encoder_features(policy: NativeMemPolicy, images: dict, batch: int = 256) -> torch.Tensor:
    """{view: [N, 3, H, W]} -> [N, V * P * Dv]: the frozen encoder's patch tokens of the policy's views, flattened."""
    out = []
    for start in range(0, len(images[policy.config.views[0]]), batch):
        x = torch.stack([images[v][start:start + batch] for v in policy.config.views], 1)
        out.append(policy.vision(x.flatten(0, 1)).reshape(len(x), -1))
    return torch.cat(out)


def fit_probe(x: torch.Tensor, y: torch.Tensor, steps: int, seed: int = 0, lr: float = 1e-3):
    """-> a function from features to positions (m) through a fitted MLP probe."""
    # MLP (2 x 256, GELU) on standardised features, MSE, Adam with cosine decay
    torch.manual_seed(seed)
    mean, std = x.mean(0), x.std(0).clamp_min(1e-4)
    net = MLP(in_features=x.shape[1], out_features=y.shape[1], num_cells=[256, 256], activation_class=torch.nn.GELU)
    optimiser = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    y_mean = y.mean(0)
    for _ in range(steps):
        rows = torch.randint(0, len(x), (256,))
        loss = F.mse_loss(net((x[rows] - mean) / std), (y[rows] - y_mean) * 10)  # decimetres: unit-scale targets
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    net.eval()
    return lambda features: net((features - mean) / std) / 10 + y_mean


def fit_state_policy(task: str, demonstrations: int, progress: bool):
    """``diag_state_bc``'s memory MLP: noisy-expert demonstrations of seed 0 in state mode, 3000 steps."""
    trajectories, _ = diag_state_bc.collect_demonstrations(task, demonstrations, 0.05, progress)
    return diag_state_bc.fit(trajectories, diag_state_bc.feature_fields(task, "memory"), 3000)[0]


def errors_mm(prediction: torch.Tensor, target: torch.Tensor) -> dict:
    error = (prediction - target) * 1000
    return {"rms_x_mm": float(error[:, 0].pow(2).mean().sqrt()), "rms_y_mm": float(error[:, 1].pow(2).mean().sqrt()),
            "rms_z_mm": float(error[:, 2].pow(2).mean().sqrt()),
            "median_xy_mm": float(error[:, :2].norm(dim=-1).quantile(0.5))}


class CameraBlockPolicy(TensorDictModuleBase):
    """A state policy whose ``("privileged", "block_pos")`` is the probe's estimate from the camera views."""

    def __init__(self, encoder: NativeMemPolicy, probe, state_policy):
        super().__init__()
        self.encoder, self.probe, self.state_policy = encoder, probe, state_policy
        self.in_keys = [("observation", v) for v in encoder.config.views] + list(state_policy.in_keys)
        self.out_keys = ["action"]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = {v: tensordict.get(("observation", v)).reshape(-1, *tensordict.get(("observation", v)).shape[-3:])
                  for v in self.encoder.config.views}
        estimate = self.probe(encoder_features(self.encoder, images)).reshape(*tensordict.batch_size, 3)
        seen = tensordict.get("privileged").clone(False).set(TARGET, estimate)
        action = self.state_policy(TensorDict(privileged=seen, batch_size=tensordict.batch_size)).get("action")
        return tensordict.set("action", action)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="model folders (e.g. runs/pbp/stage0/model)")
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--fit-episodes", type=int, default=12, help="noisy-expert episodes of seed 0 to fit on")
    parser.add_argument("--test-episodes", type=int, default=6, help="held-out episodes of seed 1000 to score")
    parser.add_argument("--steps", type=int, default=2000, help="Adam steps of each probe")
    parser.add_argument("--closed-loop", type=int, default=0, metavar="N",
                        help="also run the state memory MLP on N held-out episodes with the probed block position")
    parser.add_argument("--state-demos", type=int, default=64, help="demonstrations the state MLP is fitted on")
    parser.add_argument("--readout-only", action="store_true",
                        help="fit no probes: only each checkpoint's own scene read-out (stage.scene_weight > 0), "
                             "in the table and, with --closed-loop, in the loop")
    parser.add_argument("--json", help="write the report here")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    report = {"task": args.task, "target": TARGET, "fit_episodes": args.fit_episodes,
              "test_episodes": args.test_episodes, "steps": args.steps, "rows": {}}
    frames = {}  # image size -> (fit images, fit targets, block slice, test images, test targets, block slice)
    state_policy = []  # the memory MLP, fitted once when the first closed loop runs
    for path in args.checkpoints:
        policy, _, _ = load_checkpoint(path)
        size = policy.config.image_size
        if size not in frames:
            began = time.perf_counter()
            frames[size] = (*render_frames(args.task, args.fit_episodes, TRAIN_SEED, size, not args.no_progress),
                            *render_frames(args.task, args.test_episodes, HELDOUT_SEED, size, not args.no_progress))
            print(f"{size}x{size}: {len(frames[size][1])} fit / {len(frames[size][4])} test frames rendered "
                  f"in {time.perf_counter() - began:.0f} s")
        fit_images, fit_y, _, test_images, test_y, block = frames[size]
        report["rows"][f"mean of the fitting frames ({size} px)"] = errors_mm(fit_y.mean(0).expand_as(test_y), test_y)

        def in_the_loop(name, encoder, estimate):
            if "closed_loop" not in report:
                report["closed_loop"] = {"episodes": args.closed_loop, "rows": {}}
                state_policy.append(fit_state_policy(args.task, args.state_demos, not args.no_progress))
                report["closed_loop"]["rows"]["true block position"] = diag_state_bc.closed_loop(
                    args.task, state_policy[0], args.closed_loop, num_envs=2, progress=not args.no_progress)
            report["closed_loop"]["rows"][name] = diag_state_bc.closed_loop(
                args.task, CameraBlockPolicy(encoder, estimate, state_policy[0]), args.closed_loop,
                num_envs=2, obs_mode="rgb", image_size=size, progress=not args.no_progress)

        policy.eval()
        if policy.config.scene_dim:  # trained with stage.scene_weight: the policy's own read-out, no probe fitted
            def readout(features, policy=policy, block=block):
                return policy.predict_scene(features, len(features))[:, block]
            with torch.no_grad():
                report["rows"][f"{path} own scene read-out"] = errors_mm(
                    readout(encoder_features(policy, test_images)), test_y)
            if args.closed_loop:
                in_the_loop(f"block position read out by {path}", policy, readout)
        elif args.readout_only:
            raise SystemExit(f"--readout-only: {path} has no scene read-out (train with stage.scene_weight > 0)")
        if args.readout_only:
            continue
        torch.manual_seed(0)
        untrained = NativeMemPolicy(policy.config, policy.vocabulary).eval()
        for name, encoder in ((path, policy), (f"{path} architecture, untrained", untrained)):
            began = time.perf_counter()
            probe = fit_probe(encoder_features(encoder, fit_images), fit_y, args.steps)
            with torch.no_grad():
                row = errors_mm(probe(encoder_features(encoder, test_images)), test_y)
            row.update(image_size=size, patch_size=policy.config.patch_size, seconds=round(time.perf_counter() - began, 1))
            report["rows"][name] = row
            if args.closed_loop and encoder is not untrained:
                in_the_loop(f"block position probed from {path}", encoder, probe)
    for name, row in report["rows"].items():
        print(f"{name}: RMS x {row['rms_x_mm']:.1f} / y {row['rms_y_mm']:.1f} / z {row['rms_z_mm']:.1f} mm, "
              f"median xy {row['median_xy_mm']:.1f} mm")
    for name, row in report.get("closed_loop", {}).get("rows", {}).items():
        print(f"state memory MLP, {name}: {diag_state_bc.describe(row)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return report


if __name__ == "__main__":
    main()
