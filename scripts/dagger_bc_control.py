"""The behaviour-cloning control of the DAgger run in docs/RESULTS.md, run beside the DAgger chain.

It is the ``bc`` chain of ``nativemem dagger --bc-baseline`` (``nativemem_rl.dagger._chain``) with the
DaggerConfig of that run, alone in its own folder (``--out``), so that it does not rebuild the dataset
cache the DAgger chain is training on. Run one after the other, ``nativemem dagger --bc-baseline`` does
the same in one folder.

Usage: python scripts/dagger_bc_control.py [--iters 2] [--out runs/pbt_bc3k]
"""
import argparse
import json
from pathlib import Path

from nativemem_rl.checkpoint import read_meta
from nativemem_rl.dagger import DaggerConfig, _chain

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iters", type=int, default=2)
    parser.add_argument("--out", default="runs/pbt_bc3k")
    parser.add_argument("--policy", default="runs/pbt/stage2/model", help="stage 2 checkpoint to start from")
    args = parser.parse_args()
    cfg = DaggerConfig(policy=args.policy, task="PutBackBlock-v1", out=args.out, iters=args.iters,
                       episodes_per_iter=24, beta="0.5", steps_per_iter=3000, eval_episodes=50, bc_baseline=True,
                       progress=False, overrides=["stage.scene_weight=1", "stage.progress_weight=1"])
    saved = read_meta(cfg.policy)["extra"]["train_config"]
    demos = Path(json.loads((Path(saved["data"]["cache"]) / "manifest.json").read_text())["source"])
    rows = _chain(cfg, "bc", "bc", 500, demos)
    Path(args.out, "rows.json").write_text(json.dumps(rows, indent=2))
    print(json.dumps(rows))
