"""Diagnostic: how many steps a fresh model needs to fit the first frame of 32 episodes (one fixed batch).

At step 0 of PutBackBlock only the image tells where the block is, so this isolates how fast the
vision -> action path of a from-scratch model learns. Prints the loss and the deterministic first
action's mean absolute error and y correlation with the expert label every 50 steps.

Usage: python scripts/diag_overfit.py CACHE [--head flow|l1] [--stem patch|conv] [--lr 3e-4] [--layout-token]
"""
import argparse
import time

import torch
from tensordict.nn import InteractionType, set_interaction_type

from nativemem_rl.batches import loss_batch
from nativemem_rl.collectors.dataset import EpisodeDataset
from nativemem_rl.config import NativeMemConfig
from nativemem_rl.language import Vocabulary
from nativemem_rl.losses import ActionLoss
from nativemem_rl.policy import NativeMemPolicy

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("cache")
    parser.add_argument("--head", default="flow", choices=["flow", "l1"])
    parser.add_argument("--stem", default="patch", choices=["patch", "conv"])
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--layout-token", action="store_true")
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    dataset = EpisodeDataset(args.cache)
    data = dataset.data
    vocabulary = Vocabulary.from_instructions(dataset.instructions)
    config = NativeMemConfig(action_head=args.head, stem=args.stem, layout_token=args.layout_token)
    policy = NativeMemPolicy(config, vocabulary)
    loss = ActionLoss(policy)
    index = dataset.starts[:32].long()
    rows = data[index]
    rows.set("index", index)
    batch = loss_batch(data, rows, lengths=dataset.lengths, vocabulary=vocabulary, instructions=dataset.instructions,
                       horizon=config.chunk_size, max_words=config.max_words, target="expert")
    optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=args.lr)
    began = time.time()
    for step in range(args.steps + 1):
        value = loss(batch.clone())["loss_action"]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
        if step % 50 == 0:
            policy.eval()
            with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
                action = policy(batch.clone()).get(("vla_action", "chunk"))[:, 0]
            policy.train()
            label = batch["vla_action", "chunk"][:, 0]
            corr = torch.corrcoef(torch.stack([action[:, 1], label[:, 1]]))[0, 1].item()
            print(f"step {step}: loss {value.item():.4f}, first-action MAE {(action - label).abs().mean():.3f}, "
                  f"y correlation {corr:.3f} ({time.time() - began:.0f} s)", flush=True)
