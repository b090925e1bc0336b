"""A round's training progress (``train-progress.pt``) as a folder of small files, and back.

A round's progress file holds the weights, the AdamW moments, the sampler's state and the
loss tail, about three times the checkpoint's size: too big to commit, so a long round cut
short by the end of a session would start over on the next machine. Packed, it is a
folder of safetensors parts (none above ``--max-mb``) plus one JSON file; unpacked into
the run folder, the same ``cosfly-train dagger`` command continues the round from that
step, as it does after a kill (docs/training.md, "Replaying a run's flights"):

    python -m cosfly_policy.training.progress_pack pack \\
        runs/openvla-v13-fit/train-progress.pt artifacts/v13/openvla-fit-progress
    python -m cosfly_policy.training.progress_pack unpack \\
        artifacts/v13/openvla-fit-progress runs/openvla-v13-fit/train-progress.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

INDEX = "progress.json"
GROUPS = ("model", "opt-state")  # the two tensor families, each split into parts


def pack(progress: Path, folder: Path, max_mb: float = 19.0) -> list[Path]:
    """Write ``progress`` (a ``train-progress.pt``) as parts of at most ``max_mb`` MB under
    ``folder``; returns the files written."""
    try:
        saved = torch.load(progress, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is named, not half-used
        raise ValueError(f"{progress}: unreadable training progress ({err})") from None
    opt = saved["opt"]
    tensors = {
        "model": dict(saved["model"]),
        "opt-state": {
            f"{i}/{name}": t for i, state in opt["state"].items() for name, t in state.items()
        },
    }
    limit = max_mb * 1e6
    chunks = {group: _split(tensors[group], limit) for group in GROUPS}  # refused before writing
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.safetensors"):
        old.unlink()
    parts: dict[str, list[str]] = {}
    written = []
    for group in GROUPS:
        parts[group] = []
        for i, chunk in enumerate(chunks[group]):
            path = folder / f"{group}-{i:02d}.safetensors"
            save_file({k: t.contiguous() for k, t in chunk.items()}, path)
            parts[group].append(path.name)
            written.append(path)
    index = {
        "key": saved["key"],
        "step": int(saved["step"]),
        "elapsed": float(saved["elapsed"]),
        "losses": saved["losses"],
        "param_groups": opt["param_groups"],
        "gen": saved["gen"].tolist(),
        "parts": parts,
    }
    (folder / INDEX).write_text(json.dumps(index, indent=1))
    written.append(folder / INDEX)
    return written


def unpack(folder: Path, progress: Path) -> dict:
    """Rebuild ``progress`` from a packed ``folder``; returns the rebuilt dict."""
    try:
        index = json.loads((folder / INDEX).read_text())
        tensors = {group: {} for group in GROUPS}
        for group in GROUPS:
            for name in index["parts"][group]:
                tensors[group].update(load_file(folder / name))
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{folder}: not a packed training progress ({exc})") from None
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, t in tensors["opt-state"].items():
        i, name = key.split("/", 1)
        state.setdefault(int(i), {})[name] = t
    groups = [
        {k: tuple(v) if k == "betas" else v for k, v in group.items()}
        for group in index["param_groups"]
    ]
    saved = {
        "key": index["key"],
        "step": index["step"],
        "elapsed": index["elapsed"],
        "losses": index["losses"],
        "model": tensors["model"],
        "opt": {"state": dict(sorted(state.items())), "param_groups": groups},
        "gen": torch.tensor(index["gen"], dtype=torch.uint8),
    }
    progress.parent.mkdir(parents=True, exist_ok=True)
    tmp = progress.with_name(progress.name + ".tmp")
    torch.save(saved, tmp)
    tmp.replace(progress)
    return saved


def _split(tensors: dict[str, torch.Tensor], limit: float) -> list[dict[str, torch.Tensor]]:
    chunks: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for name, t in tensors.items():
        nbytes = t.numel() * t.element_size()
        if nbytes > limit:  # a part holds whole tensors; one alone above the limit cannot split
            raise ValueError(f"{name}: {nbytes / 1e6:.2f} MB, above {limit / 1e6} MB")
        if chunks[-1] and size + nbytes > limit:
            chunks.append({})
            size = 0
        chunks[-1][name] = t
        size += nbytes
    return chunks


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="train-progress.pt -> a folder of small files")
    a.add_argument("progress", type=Path)
    a.add_argument("folder", type=Path)
    a.add_argument("--max-mb", type=float, default=19.0, help="largest part (default 19)")
    b = sub.add_parser("unpack", help="a packed folder -> train-progress.pt")
    b.add_argument("folder", type=Path)
    b.add_argument("progress", type=Path)
    args = p.parse_args(argv)
    try:
        if args.cmd == "pack":
            files = pack(args.progress, args.folder, args.max_mb)
            step = json.loads((args.folder / INDEX).read_text())["step"]
            print(f"packed step {step} into {len(files)} files under {args.folder}")
        else:
            saved = unpack(args.folder, args.progress)
            print(f"wrote {args.progress} (step {saved['step']})")
    except ValueError as exc:
        p.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
