"""``nativemem diag state-bc``: behaviour cloning from privileged state, what the demonstrations teach without
vision.

Collects noisy-expert episodes as the cpu-small preset does (DART noise std 0.05, clean expert labels,
training collection seed 0) in state mode, so nothing is rendered; fits an MLP from the privileged
fields the scripted expert itself reads to the clean expert action; and runs the MLP closed loop,
queried every control step, on held-out episodes of the evaluation seed, with the evaluator's own
episode loop (`run_episodes`: stage success, failures, the stuck detector).

Three feature sets can be fitted from the same episodes:
- ``memory``: every field the expert reads, including the task's recorded progress (stage reached,
  original pad) and the steps since the last event (the expert waits at the neutral pose after each
  event), which a camera policy has to keep in memory;
- ``timer``: the scene and the steps since the last event, without the recorded progress;
- ``memory-free``: only what the current scene shows;
- ``memory-ordered`` (ClickButtons): ``memory`` with the buttons' positions listed in the instructed order
  instead of by colour plus the order, so the colour-to-button lookup is done for the learner and only
  the indexing by the recorded progress is left to learn.

``--position-noise MM ...`` evaluates each fitted MLP again with Gaussian noise of that standard deviation
(millimetres, drawn afresh every step) on every object position it reads: a stand-in for the
localisation error of a camera policy, to see how precise perception must be.

If ``memory`` reaches the expert's success, 64 demonstrations and a per-step policy suffice and a
camera policy's failures are perception; if it does not, behaviour cloning of this expert is itself
the bottleneck.

``--episodes 64 256 1024`` gives a learning curve: the largest number is collected once and each fit
uses the first N of those episodes (so the smaller sets are nested in the larger); ``--plot PNG`` draws
success and S1 against the number of demonstrations, one line per feature set.

Usage: nativemem diag state-bc --task PutBackBlock-v1 [--episodes 64 [256 ...]] [--steps 3000]
       [--eval-episodes 50] [--position-noise 0 5 10] [--json OUT] [--plot PNG]
"""
import argparse
import json
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import MLP

from nativemem_rl.collectors.policies import LABEL_KEY, make_policy
from nativemem_rl.envs import make_expert
from nativemem_rl.envs.checks import check_task_options
from nativemem_rl.eval.episodes import HELDOUT_SEED, StepPolicy, num_stages, run_episodes
from nativemem_rl.eval.report import summarize
from nativemem_rl.tools.diag_args import state_bc_arguments

#: privileged fields invisible in the current scene: the recorded progress, and the clock of the waits
PROGRESS_FIELDS = ("stage", "original_pad")
TIMER_FIELDS = ("steps_since_event", "delay_steps")
FEATURE_SETS = {"memory": (), "timer": PROGRESS_FIELDS, "memory-free": PROGRESS_FIELDS + TIMER_FIELDS,
                "memory-ordered": ()}


def buttons_in_order(privileged: TensorDictBase) -> torch.Tensor:
    """[*batch, 3, 2] button positions, the j-th the j-th to press (``order`` indexes ``button_xy``)."""
    order = privileged.get("order").long()
    return privileged.get("button_xy").gather(-2, order[..., None].expand(*order.shape, 2))


#: memory-ordered's field in place of these two, computed from them by buttons_in_order
ORDERED, ORDERED_FROM = "button_xy_in_order", ("button_xy", "order")
#: object positions a camera policy has to localise
POSITION_FIELDS = ("block_pos", "pad_xy", "centre_xy", "button_xy")
#: integer fields read as categories (one-hot, this many classes)
CATEGORIES = {"stage": 4, "original_pad": 5, "order": 3}
TRAIN_SEED = 0


def feature_fields(task: str, features: str) -> list[str]:
    if features not in FEATURE_SETS:
        raise ValueError(f"unknown feature set {features!r}; choose one of {list(FEATURE_SETS)}")
    fields = [f for f in make_expert(task).fields if f not in FEATURE_SETS[features]]
    if features == "memory-ordered":
        if not set(ORDERED_FROM) <= set(fields):
            raise ValueError(f"feature set {features!r} needs the fields {list(ORDERED_FROM)}, which {task} has not")
        fields = [f for f in fields if f not in ORDERED_FROM] + [ORDERED]
    return fields


def source_fields(fields: list[str]) -> list[str]:
    """The privileged fields that ``fields`` are read or computed from."""
    return [f for name in fields for f in (ORDERED_FROM if name == ORDERED else (name,))]


def encode(privileged: TensorDictBase, fields: list[str]) -> torch.Tensor:
    """[*batch, F] float features from the privileged fields (categories one-hot)."""
    batch = privileged.batch_dims
    parts = []
    for name in fields:
        value = buttons_in_order(privileged) if name == ORDERED else privileged.get(name)
        if name in CATEGORIES:
            value = F.one_hot(value.long(), CATEGORIES[name])
        parts.append(value.float().flatten(batch))
    return torch.cat(parts, -1)


class StateBCPolicy(TensorDictModuleBase):
    """MLP on normalised privileged features -> action in [-1, 1]."""

    def __init__(self, fields: list[str], mean: torch.Tensor, std: torch.Tensor, hidden: int = 256):
        super().__init__()
        self.fields = fields
        self.position_noise = 0.0  # metres, on the POSITION_FIELDS read at each step
        self._generator = torch.Generator().manual_seed(0)
        self.in_keys, self.out_keys = [("privileged", f) for f in source_fields(fields)], ["action"]
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.net = MLP(in_features=mean.numel(), out_features=4, num_cells=[hidden, hidden, hidden],
                       activation_class=torch.nn.GELU)

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.mean) / self.std)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        privileged = tensordict.get("privileged")
        if self.position_noise > 0:
            privileged = privileged.select(*source_fields(self.fields)).clone()
            for name in POSITION_FIELDS:
                if name in privileged.keys():
                    value = privileged.get(name)
                    privileged.set(name, value + self.position_noise * torch.randn(value.shape, generator=self._generator))
        features = encode(privileged, self.fields)
        return tensordict.set("action", self.predict(features).clamp(-1.0, 1.0))


def collect_demonstrations(task: str, episodes: int, noise_std: float, progress: bool, task_kwargs=None):
    """-> (trajectories of the noisy expert with expert labels, their success rate); ``task_kwargs``: task
    options of the demonstrations' env (e.g. ClickButtons' ``orders_per_layout``)."""
    trajectories, successes = _collect(task, episodes, noise_std, progress, task_kwargs)
    return trajectories, sum(successes) / len(successes)


def _collect(task: str, episodes: int, noise_std: float, progress: bool,
             task_kwargs=None) -> tuple[list, list[bool]]:
    behaviour = StepPolicy(make_policy("expert", task, None, seed=TRAIN_SEED, expert_labels=True,
                                       noise_std=noise_std))
    records, trajectories, _ = run_episodes(task, behaviour, episodes=episodes, num_envs=1, seed=TRAIN_SEED,
                                            obs_mode="state", keep=episodes, progress=progress,
                                            task_kwargs=task_kwargs or None)
    return trajectories, [r["success"] for r in records]


def stored_demonstrations(path: str, task: str, episodes: int, noise_std: float, progress: bool, task_kwargs=None):
    """``collect_demonstrations``, kept in ``path`` (torch.save) for later fits: a file holding at least
    ``episodes`` of the same task, noise and task options is read instead (the first ``episodes`` of it;
    collection is deterministic, so they are the episodes a fresh collection would give); anything else is
    collected anew."""
    file, options = Path(path), dict(task_kwargs or {})
    if file.is_file():
        stored = torch.load(file, weights_only=False)
        same = (stored["task"], stored["noise_std"], stored.get("task_kwargs", {})) == (task, noise_std, options)
        if same and len(stored["trajectories"]) >= episodes:
            return stored["trajectories"][:episodes], sum(stored["successes"][:episodes]) / episodes
        print(f"{file} holds {len(stored['trajectories'])} episodes of {stored['task']} at noise "
              f"{stored['noise_std']} with options {stored.get('task_kwargs', {})}: collecting {episodes} of "
              f"{task} at noise {noise_std} with options {options} instead")
    trajectories, successes = _collect(task, episodes, noise_std, progress, options)
    torch.save({"task": task, "noise_std": noise_std, "task_kwargs": options, "trajectories": trajectories,
                "successes": successes}, file)
    return trajectories, sum(successes) / episodes


def fit(trajectories, fields: list[str], steps: int, batch: int = 256, lr: float = 1e-3, seed: int = 0):
    """-> (policy, first loss, mean of the last 50 losses, training rows): MSE on the clean expert action."""
    torch.manual_seed(seed)
    x = torch.cat([encode(t.get("privileged"), fields) for t in trajectories])
    y = torch.cat([t.get(LABEL_KEY) for t in trajectories])
    policy = StateBCPolicy(fields, x.mean(0), x.std(0).clamp_min(1e-3))
    optimiser = torch.optim.Adam(policy.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    losses = []
    for _ in range(steps):
        rows = torch.randint(0, len(x), (batch,))
        loss = F.mse_loss(policy.predict(x[rows]), y[rows])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        losses.append(loss.item())
    return policy.eval(), losses[0], sum(losses[-50:]) / len(losses[-50:]), len(x)


def closed_loop(task: str, policy, episodes: int, *, num_envs: int = 1, obs_mode: str = "state",
                image_size: int = 64, progress: bool = True) -> dict:
    """Success, stages, failures and stuck share of ``policy`` queried every step on held-out episodes."""
    records, _, _ = run_episodes(task, StepPolicy(policy), episodes=episodes, num_envs=num_envs, obs_mode=obs_mode,
                                 image_size=image_size, progress=progress)
    summary = summarize(records, num_stages(task), [])
    return {k: summary[k] for k in ("success_rate", "ci_low", "ci_high", "stage_success", "failures",
                                    "stuck_share_of_steps")}


def describe(row: dict) -> str:
    stages = " ".join(f"{k} {v:.0%}" for k, v in row["stage_success"].items())
    return (f"success {row['success_rate']:.0%} [{row['ci_low']:.0%}, {row['ci_high']:.0%}], {stages}; "
            f"failures {row['failures']}")


def plot_learning_curve(report: dict, path: str) -> None:
    """Held-out success (with its 95% interval) and S1 against the number of demonstrations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for features in report["features"]:
        rows = [r for r in report["rows"].values() if r["features"] == features and r["position_noise_mm"] == 0]
        n = [r["demonstrations"] for r in rows]
        success = [r["success_rate"] for r in rows]
        err = [[r["success_rate"] - r["ci_low"] for r in rows], [r["ci_high"] - r["success_rate"] for r in rows]]
        line = ax.errorbar(n, success, yerr=err, marker="o", capsize=3, label=f"{features}: success")
        ax.plot(n, [r["stage_success"]["S1"] for r in rows], ls="--", marker=".", color=line[0].get_color(),
                label=f"{features}: S1")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("noisy-expert demonstrations")
    ax.set_ylabel(f"held-out success ({report['eval_episodes']} episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{report['task']}: behaviour cloning from privileged state", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def state_bc(args) -> dict:
    """Fit and evaluate the privileged-state MLPs; returns the report (also written to ``--json``)."""
    torch.set_num_threads(1)

    if min(args.episodes) < 1:
        raise ValueError(f"--episodes {args.episodes}: every number of demonstrations must be at least 1")
    sizes = sorted(set(args.episodes))
    options = {"orders_per_layout": args.orders_per_layout} if args.orders_per_layout != 1 else {}
    check_task_options(args.task, options)  # before the demonstrations are read
    began = time.perf_counter()
    if args.demos:
        trajectories, demo_success = stored_demonstrations(args.demos, args.task, sizes[-1], args.noise_std,
                                                           not args.no_progress, options)
    else:
        trajectories, demo_success = collect_demonstrations(args.task, sizes[-1], args.noise_std,
                                                            not args.no_progress, options)
    report = {"task": args.task, "episodes": sizes, "noise_std": args.noise_std, "demonstration_options": options,
              "demonstration_success": demo_success, "collect_s": round(time.perf_counter() - began, 1),
              "steps": args.steps, "eval_episodes": args.eval_episodes, "eval_seed": HELDOUT_SEED,
              "features": args.features, "rows": {}}
    print(f"{sizes[-1]} demonstrations, {demo_success:.0%} successful, {report['collect_s']} s")
    for size in sizes:
        for features in args.features:
            fields = feature_fields(args.task, features)
            began = time.perf_counter()
            policy, first, last, rows = fit(trajectories[:size], fields, args.steps)
            fit_s = time.perf_counter() - began
            for noise_mm in args.position_noise:
                policy.position_noise = noise_mm / 1000
                row = {"features": features, "demonstrations": size, "fields": fields, "position_noise_mm": noise_mm,
                       "rows": rows, "loss_first": first, "loss_last": last, "fit_s": round(fit_s, 1),
                       **closed_loop(args.task, policy, args.eval_episodes, progress=not args.no_progress)}
                name = features if noise_mm == 0 else f"{features}, position noise {noise_mm:g} mm"
                name = name if len(sizes) == 1 else f"{name}, {size} demonstrations"
                report["rows"][name] = row
                print(f"{name}: {describe(row)}; loss {first:.3f} -> {last:.4f} on {rows} rows")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    if args.plot:
        plot_learning_curve(report, args.plot)
    return report


def main(argv=None) -> dict:
    """``nativemem diag state-bc`` with its options as a list, returning the report (for tests and notebooks)."""
    parser = argparse.ArgumentParser(prog="nativemem diag state-bc", description=__doc__.split("\n\n")[0])
    state_bc_arguments(parser)
    return state_bc(parser.parse_args(argv))
