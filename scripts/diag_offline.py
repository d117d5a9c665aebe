"""Diagnostic: a stage 0 checkpoint's first action on held-out expert episodes, without a simulator.

For every step of every episode in a dataset cache, the deterministic first action of the
policy's chunk is compared with the expert label ("expert", "action"). Printed: the mean
absolute error over all steps, over the first --early steps (the reach, decided by where
the object lies in the image) and per task stage reached (for PutBackBlock, stage 2 = after the
press: where to put the block back is in memory only), and how often the policy's first y
action at step 0 has the expert's sign. A checkpoint with a memory tokenizer reads memory as
in stage 2 (q̂ of the first frame and the most recent frames, at the checkpoint's rate and
capacity; the validation cache gets a token cache file).

With --random the chunk is sampled as a collector samples it (TorchRL's default exploration type,
RANDOM: flow matching starts from Gaussian noise) instead of deterministically (from zero noise).

Usage: python scripts/diag_offline.py CHECKPOINT VALIDATION_CACHE [--early 24] [--random]
"""
import argparse

import torch
from tensordict.nn import InteractionType, set_interaction_type

from nativemem_rl.batches import loss_batch
from nativemem_rl.checkpoint import load_checkpoint
from nativemem_rl.collectors.dataset import EpisodeDataset, history_indices
from nativemem_rl.schedule import MemorySchedule
from nativemem_rl.token_cache import read_token_cache, write_token_cache


def first_action_errors(policy, dataset, early: int, batch: int = 64, token_cache=None, memory_cfg=None,
                        mode=InteractionType.DETERMINISTIC):
    data, views = dataset.data, [("observation", v) for v in policy.config.views]
    index = torch.arange(len(dataset))
    errors, labels, predicted = [], [], []
    for chunk in index.split(batch):
        rows = data[chunk]
        rows.set("index", chunk)
        if token_cache is not None:
            h_index, h_mask = history_indices(rows, dataset.starts, **memory_cfg)
            rows.set(("history", "index"), h_index)
            rows.set(("history", "mask"), h_mask)
        td = loss_batch(data, rows, lengths=dataset.lengths, vocabulary=policy.vocabulary,
                        instructions=dataset.instructions, horizon=policy.config.chunk_size,
                        max_words=policy.config.max_words, views=views, target="expert",
                        memory="none" if token_cache is None else "cached", token_cache=token_cache)
        with torch.no_grad(), set_interaction_type(mode):
            action = policy(td).get(("vla_action", "chunk"))[:, 0]
        label = data.get(("expert", "action"))[chunk].float()
        errors.append((action - label).abs())
        labels.append(label)
        predicted.append(action)
    per_dim, labels, predicted = torch.cat(errors), torch.cat(labels), torch.cat(predicted)
    errors = per_dim.mean(-1)
    step, stage = data.get("step"), data.get(("next", "stage")).reshape(-1)
    first = step == 0
    per_stage = {f"mae_stage{int(s)}": errors[stage == s].mean().item() for s in stage.unique()}
    return {"mae_all": errors.mean().item(), "mae_per_action_dim": [round(v, 4) for v in per_dim.mean(0).tolist()],
            f"mae_first_{early}": errors[step < early].mean().item(), **per_stage,
            "y_sign_at_step0": (predicted[first, 1].sign() == labels[first, 1].sign()).float().mean().item(),
            "episodes": int(first.sum())}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("cache")
    parser.add_argument("--early", type=int, default=24)
    parser.add_argument("--random", action="store_true", help="sample as a collector does (from Gaussian noise)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, tokenizer, meta = load_checkpoint(args.checkpoint)
    policy.eval()
    tokens = memory_cfg = None
    if tokenizer is not None:
        info = write_token_cache(args.checkpoint, args.cache)
        tokens = read_token_cache(info["path"], args.cache, expect_hash=info["tokenizer_hash"])[0]
        schedule = MemorySchedule.from_checkpoint(args.checkpoint)
        memory_cfg = {"every": schedule.update_every, "capacity": schedule.capacity, "pin_first": schedule.pin_first}
    result = first_action_errors(policy, EpisodeDataset(args.cache), args.early, token_cache=tokens,
                                 memory_cfg=memory_cfg,
                                 mode=InteractionType.RANDOM if args.random else InteractionType.DETERMINISTIC)
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()})
