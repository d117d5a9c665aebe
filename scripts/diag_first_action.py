"""Diagnostic: the first action of a checkpoint at the reset state of training episodes, next to the expert's.

Usage: python scripts/diag_first_action.py CHECKPOINT   (PutBackBlock-v1, collection seed 0, episodes 0-2)
"""
import sys

import torch
from tensordict.nn import set_interaction_type, InteractionType
from nativemem_rl.envs.factory import make_scheduled_env
from nativemem_rl.envs import make_expert
from nativemem_rl.checkpoint import load_checkpoint
torch.set_num_threads(1)
if __name__ == "__main__":
    policy, tok, meta = load_checkpoint(sys.argv[1]); policy.eval()
    print("default interaction", policy.default_interaction_type)
    env = make_scheduled_env("PutBackBlock-v1", [[0, 1, 2]], seed=0, obs_mode="rgb", image_size=64)
    for ep in range(3):
        td = env.reset()
        e = make_expert("PutBackBlock-v1")(td.clone()).get("action")
        print("ep", ep, "expert", [round(x, 2) for x in e.reshape(-1).tolist()])
        for mode in (InteractionType.DETERMINISTIC, InteractionType.RANDOM, None):
            outs = []
            for rep in range(3 if mode == InteractionType.RANDOM else 1):
                with torch.no_grad():
                    if mode is None:
                        p = policy(td.clone()).get(("vla_action", "chunk"))[..., 0, :]
                    else:
                        with set_interaction_type(mode):
                            p = policy(td.clone()).get(("vla_action", "chunk"))[..., 0, :]
                outs.append([round(x, 2) for x in p.reshape(-1).tolist()])
            print("   ", mode, outs)
    env.close()
