"""``scripts/diag_rollouts.py``: where a policy's rollout stops following the expert.

The stall detector is checked on a constructed trajectory (the arm freezes at a known step while the
command keeps pushing), the report on a real expert-labelled rollout written to MCAP and cached.
"""

import importlib.util
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import build_cache

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "diag_rollouts.py"
spec = importlib.util.spec_from_file_location("diag_rollouts", SCRIPT)
diag = importlib.util.module_from_spec(spec)
spec.loader.exec_module(diag)


def frozen_arm_episode(length=60, freeze_at=10):
    """TCP moves 5 mm per step in +x until freeze_at, then stays; the policy always commands +x, the expert -x."""
    x = torch.cat([torch.arange(freeze_at + 1) * 0.005, torch.full((length - freeze_at - 1,), freeze_at * 0.005)])
    state = torch.zeros(length, 16)
    state[:, -7] = x
    return TensorDict({"action": torch.tensor([0.3, 0.0, 0.0, 1.0]).expand(length, 4).clone(),
                       "expert": {"action": torch.tensor([-0.5, 0.0, 0.0, 1.0]).expand(length, 4).clone()},
                       "observation": {"state": state},
                       "next": {"stage": torch.zeros(length, 1, dtype=torch.int64)}}, batch_size=[length])


def test_a_frozen_arm_pushing_away_from_the_expert_is_reported_from_the_step_it_froze():
    report = diag.episode_report(frozen_arm_episode(freeze_at=10))
    assert report["stuck_since"] == 10 and report["stuck_runs"] == [(10, 49)]
    assert report["stuck_cosine"] == -1.0
    assert report["stuck_tcp_mm"] == [50, 0, 0]
    assert report["mae_per_action_dim"] == [0.8, 0.0, 0.0, 0.0]
    # fewer still steps than required: no stall
    assert diag.episode_report(frozen_arm_episode(length=25, freeze_at=10))["stuck_since"] is None
    # an arm that moves again before the end got free: not stuck
    freed = frozen_arm_episode(freeze_at=10)
    freed["observation", "state"][-1, -7] += 0.01
    report = diag.episode_report(freed)
    assert report["stuck_since"] is None and report["stuck_runs"] == [(10, 48)] and report["stuck_steps"] == 48
    # a still arm that is not commanded to move is waiting, not stuck
    resting = frozen_arm_episode(freeze_at=10)
    resting["action"][:, :3] = 0.0
    assert diag.episode_report(resting)["stuck_since"] is None


def test_rollouts_without_expert_labels_are_refused_by_name():
    episode = frozen_arm_episode()
    del episode["expert"]
    with pytest.raises(KeyError, match="expert-labels"):
        diag.episode_report(episode)


def test_report_of_a_real_expert_labelled_rollout(tmp_path):
    collect(CollectConfig(task="PutBackBlock-v1", episodes=2, out=str(tmp_path / "demos"), policy="random",
                          expert_labels=True, progress=False))
    build_cache(tmp_path / "demos", tmp_path / "cache")
    result = diag.rollout_report(str(tmp_path / "cache"))
    assert len(result["episodes"]) == 2
    for r in result["episodes"]:
        assert r["length"] > 0 and len(r["mae_per_action_dim"]) == 4
        assert max(r["mae_per_action_dim"][:3]) > 0.05  # a random policy does not follow the expert
    assert 0.0 <= result["stuck_share_of_steps"] <= 1.0
