"""Average the weights of checkpoints of one training chain (e.g. the last DAgger iterations) into one.

A uniform average of models fine-tuned one after another from each other (a "model soup" of one
chain) smooths out how much each iteration's result swings. Every checkpoint must have the same
model config and vocabulary, and every one but the last must be an ancestor of the last (its
``stage.init`` chain): the average then saw no episode the last one did not, so the evaluator's
held-out check, which follows the last one's chain, holds for the average too. The output is a
checkpoint folder like any other (the last one's config and training record, plus ``averaged_from``).

Usage: python scripts/average_checkpoints.py OUT CHECKPOINT [CHECKPOINT ...]
"""
import argparse
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from nativemem_rl.model.checkpoint import lineage, load_checkpoint, save_checkpoint


def _same_weights(a: torch.nn.Module | None, b: torch.nn.Module | None) -> bool:
    if a is None or b is None:
        return a is b
    ta, tb = TensorDict.from_module(a), TensorDict.from_module(b)
    return set(ta.keys(True, True)) == set(tb.keys(True, True)) and bool((ta == tb).all())


def average_checkpoints(folders: list[str], out: str | Path) -> Path:
    if len(folders) < 2:
        raise ValueError("give at least two checkpoints")
    last = folders[-1]
    chain = [folder.resolve() for folder, _ in lineage(last)]
    strangers = [f for f in folders[:-1] if Path(f).resolve() not in chain]
    if strangers:
        raise ValueError(f"{strangers[0]} is not in the stage.init chain of {last}; average "
                         "checkpoints of one chain (the held-out check follows the last one's)")
    policy, tokenizer, meta = load_checkpoint(last)
    weights = []
    for folder in folders:
        other, other_tokenizer, other_meta = load_checkpoint(folder)
        if other_meta["model"] != meta["model"] or other.vocabulary.tokens != policy.vocabulary.tokens:
            raise ValueError(f"{folder} has another model config or vocabulary than {last}")
        if not _same_weights(other_tokenizer, tokenizer):  # the memory tokens are the last one's, unaveraged
            raise ValueError(f"{folder} has another memory tokenizer than {last}")
        weights.append(TensorDict.from_module(other))
    torch.stack(weights).mean(0).to_module(policy)
    extra = {**meta.get("extra", {}), "averaged_from": [str(f) for f in folders]}
    return save_checkpoint(out, policy, tokenizer, extra=extra)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", help="checkpoint folder to write")
    parser.add_argument("checkpoints", nargs="+", help="checkpoint folders, the last one's descendants excluded")
    args = parser.parse_args(argv)
    try:
        print(f"averaged {len(args.checkpoints)} checkpoints -> {average_checkpoints(args.checkpoints, args.out)}")
    except ValueError as err:
        print(f"average_checkpoints: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
