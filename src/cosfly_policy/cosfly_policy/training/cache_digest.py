"""A DAgger run's cached decisions summed up per round: shards, samples, one SHA-256.

A replayed run (docs/training.md, "Replaying a run's flights") holds the same cache as the
run it replays exactly when every round's digest matches the one committed beside the
run's checkpoints:

    python -m cosfly_policy.training.cache_digest runs/ship-v13/dagger-v8 \\
        > artifacts/v13/cache-digest.json
    python -m cosfly_policy.training.cache_digest runs/replay-v13/dagger-v8 \\
        --check artifacts/v13/cache-digest.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path


def round_digest(round_dir: Path) -> dict:
    """Every file of every finished shard of one round, in name order, hashed together."""
    sha = hashlib.sha256()
    shards = sorted(p for p in round_dir.glob("shard-*") if not p.name.endswith(".tmp"))
    samples = 0
    for shard in shards:
        try:
            samples += len(json.loads((shard / "prompts.json").read_text()))
        except (OSError, ValueError) as exc:
            raise ValueError(f"corrupt cache shard {shard}: {exc}") from exc
        for f in sorted(shard.iterdir()):
            sha.update(f"{shard.name}/{f.name}\n".encode())
            sha.update(f.read_bytes())
    return {"shards": len(shards), "samples": samples, "sha256": sha.hexdigest()}


def run_digest(run: Path) -> dict[str, dict]:
    """{"round-0": round_digest, ...} for a ``cosfly-train dagger`` run folder."""
    rounds = sorted(run.glob("round-[0-9]*"), key=lambda p: int(p.name.split("-")[1]))
    if not rounds:
        raise ValueError(f"{run}: no round-N folders (not a cosfly-train dagger run)")
    return {r.name: round_digest(r) for r in rounds}


def differing_rounds(digest: dict, committed: dict) -> list[str]:
    """The committed rounds this digest does not match (a round missing here differs too);
    rounds the committed digest does not cover are not checked."""
    return [r for r in sorted(committed) if digest.get(r) != committed[r]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a cosfly-train dagger run folder")
    p.add_argument("--check", type=Path, help="a committed digest: exit 1 where a round differs")
    args = p.parse_args(argv)
    try:
        digest = run_digest(args.run)
        committed = json.loads(args.check.read_text()) if args.check else None
    except (OSError, ValueError) as exc:
        p.error(str(exc))
    if committed is None:
        print(json.dumps(digest, indent=1))
        return 0
    differ = differing_rounds(digest, committed)
    for r in differ:
        print(f"{r}: {digest.get(r)} != committed {committed[r]}", file=sys.stderr)
    for r in sorted(set(digest) - set(committed)):
        print(f"{r}: not in the committed digest, not checked", file=sys.stderr)
    print("cache matches" if not differ else f"cache differs in {', '.join(differ)}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
