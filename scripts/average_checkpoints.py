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

from nativemem_rl.checkpoint import load_checkpoint, read_meta, save_checkpoint


def ancestors(folder: str | Path) -> list[Path]:
    """``folder`` and every checkpoint its training started from (``stage.init``), nearest first."""
    chain, current = [], Path(folder)
    while current and (current / "config.json").is_file() and current.resolve() not in chain:
        chain.append(current.resolve())
        init = read_meta(current).get("extra", {}).get("train_config", {}).get("stage", {}).get("init")
        current = Path(init) if init else None
    return chain


def _same_weights(a: torch.nn.Module | None, b: torch.nn.Module | None) -> bool:
    if a is None or b is None:
        return a is b
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def average_checkpoints(folders: list[str], out: str | Path) -> Path:
    if len(folders) < 2:
        raise ValueError("give at least two checkpoints")
    last = folders[-1]
    lineage = ancestors(last)
    strangers = [f for f in folders[:-1] if Path(f).resolve() not in lineage]
    if strangers:
        raise ValueError(f"{strangers[0]} is not in the stage.init chain of {last}; average "
                         "checkpoints of one chain (the held-out check follows the last one's)")
    policy, tokenizer, meta = load_checkpoint(last)
    states = []
    for folder in folders:
        other, other_tokenizer, other_meta = load_checkpoint(folder)
        if other_meta["model"] != meta["model"] or other.vocabulary.tokens != policy.vocabulary.tokens:
            raise ValueError(f"{folder} has another model config or vocabulary than {last}")
        if not _same_weights(other_tokenizer, tokenizer):  # the memory tokens are the last one's, unaveraged
            raise ValueError(f"{folder} has another memory tokenizer than {last}")
        states.append(other.state_dict())
    averaged = {k: torch.stack([s[k].float() for s in states]).mean(0).to(v.dtype) if v.is_floating_point() else v
                for k, v in policy.state_dict().items()}
    policy.load_state_dict(averaged)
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
