"""Task progress is part of the env state: a restored state (or a replayed episode) has one moment's
physics and that same moment's progress."""

import pytest
import torch
from torchrl.envs.utils import step_mdp

from nativemem_rl.envs import MEMORY_TASKS, make_env, make_expert


def _moment(env, expert, td):
    """What must come back with a restored state: the outcome, the privileged state, the expert's action."""
    base = env.base
    info = {k: v.clone() for k, v in base.evaluate().items()}
    priv = {k: v.clone() for k, v in base.privileged_state().items()}
    probe = td.select("privileged").clone()
    for k, v in priv.items():
        probe.set(("privileged", k), v.reshape(probe.get(("privileged", k)).shape))
    action = expert(probe)["action"].clone()
    return info, priv, action, list(base.instructions)


def _assert_same(saved, now, what):
    (info0, priv0, act0, text0), (info1, priv1, act1, text1) = saved, now
    for k in info0:
        assert torch.equal(info0[k], info1[k]), f"{what}: evaluate()[{k!r}] {info0[k]} != {info1[k]}"
    for k in priv0:
        assert torch.allclose(priv0[k].float(), priv1[k].float(), atol=1e-5), f"{what}: privileged {k}"
    assert torch.allclose(act0, act1, atol=1e-5), f"{what}: expert action {act0} != {act1}"
    assert text0 == text1, what


@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_restored_state_brings_back_the_progress_of_its_moment(task):
    env = make_env(task, obs_mode="state", seed=0)
    expert = make_expert(task)
    base = env.base
    td = env.reset()
    saved = {}  # stage -> (state dict, flat state, moment)
    for step in range(env.max_episode_steps):
        stage = int(td["stage"].reshape(-1)[0])
        if stage not in saved and (stage > 0 or step == 5):
            saved[stage] = (base.get_state_dict(), base.get_state().clone(), _moment(env, expert, td))
        td = env.step(expert(td))
        if bool(td["next", "done"].any()):
            break
        td = step_mdp(td)
    last = int(td["next", "stage"].reshape(-1)[0])
    assert bool(td["next", "success"].all()), f"{task}: the expert did not finish (stage {last})"
    assert set(range(base.NUM_STAGES)) <= set(saved), f"{task}: stages saved {sorted(saved)}"
    names = base.task_state_names()
    assert {"elapsed_steps", "stage_reached", *type(base).TASK_STATE} <= set(names)
    for stage, (state, flat, moment) in sorted(saved.items(), reverse=True):
        assert set(state["task"]) == set(names)
        assert flat.shape[-1] == base.get_state().shape[-1]
        base.set_state_dict(state)
        _assert_same(moment, _moment(env, expert, td), f"{task} stage {stage} (state dict)")
        base.set_state_dict(saved[max(saved)][0])  # away again, then back through the flat vector
        base.set_state(flat)
        _assert_same(moment, _moment(env, expert, td), f"{task} stage {stage} (flat state)")
    env.close()
