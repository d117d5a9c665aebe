"""Fuzz the MCAP episode reader with many more inputs than the test suite does, and print the tally.

Every input is a damaged copy of a real ``write_episode`` file (byte mutations at uniform random
offsets, PNG and JPEG episodes) or a crafted, structurally valid file that breaks one invariant of an
episode (tests/test_fuzz_mcap.py has both generators). Each outcome is one of

- rejected:  ``read_episode`` raised ``EpisodeFileError`` naming the file
- harmless:  it decoded to exactly the original episode (the byte carried no content)
- unchanged: the mutation left the bytes as they were (not a real input)
- FAILED:    any other exception escaped, or different content was read silently

    python scripts/fuzz_mcap.py --inputs 20000 --seed 0 [--json runs/fuzz_mcap.json]

Exit status 1 if anything FAILED.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_fuzz_mcap import BYTE_MUTATIONS, CRAFTED, TOPICS, classify, craft, mutate_bytes, write_original  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=20000, help="byte-mutated inputs per image format")
    parser.add_argument("--crafted", type=int, default=2000, help="crafted structurally valid inputs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the tally here")
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    tally: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    failures = []
    began = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for image_format in ("png", "jpeg"):
            sub = folder / image_format
            sub.mkdir()
            data, original = write_original(sub, image_format)
            target = sub / "episode_000001.mcap"
            for _ in range(args.inputs):
                kind = rng.choice(BYTE_MUTATIONS)
                offset, payload = rng.randrange(len(data)), rng.randbytes(rng.randint(1, 16))
                try:
                    outcome = classify(target, mutate_bytes(data, kind, offset, payload), data, original)
                except AssertionError as err:
                    outcome = "FAILED"
                    failures.append({"format": image_format, "kind": kind, "offset": offset,
                                     "payload": payload.hex(), "error": str(err)})
                tally[f"{image_format} {kind}"][outcome] += 1
        data, original = write_original(folder, "png")
        target = folder / "episode_000002.mcap"
        for _ in range(args.crafted):
            kind, topic, index = rng.choice(CRAFTED), rng.choice(TOPICS), rng.randrange(21)
            try:
                outcome = classify(target, craft(data, kind, topic, index, rng.randbytes(4)), data, original)
            except AssertionError as err:
                outcome = "FAILED"
                failures.append({"crafted": kind, "topic": topic, "index": index, "error": str(err)})
            tally[f"crafted {kind}"][outcome] += 1
    total = collections.Counter()
    for counts in tally.values():
        total.update(counts)
    outcomes = ("rejected", "harmless", "unchanged", "FAILED")
    print("| input | " + " | ".join(outcomes) + " |")
    print("|---|" + "---|" * len(outcomes))
    for name in sorted(tally):
        print(f"| {name} | " + " | ".join(str(tally[name][o]) for o in outcomes) + " |")
    print("| **all** | " + " | ".join(f"**{total[o]}**" for o in outcomes) + " |")
    seconds = time.perf_counter() - began
    print(f"{sum(total.values())} inputs in {seconds:.0f} s (seed {args.seed}); silently accepted or escaped: "
          f"{total['FAILED']}")
    for failure in failures[:10]:
        print("FAILED", failure)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"seed": args.seed, "seconds": round(seconds, 1),
                                               "total": dict(total), "by_input": {k: dict(v) for k, v in tally.items()},
                                               "failures": failures}, indent=2))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
