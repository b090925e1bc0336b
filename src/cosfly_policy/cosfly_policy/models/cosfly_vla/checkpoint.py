"""CosFly-VLA checkpoints: a directory with ``model.safetensors`` (weights) and
``config.json`` (format name and version, the model config, the action normaliser, the
tokenizer's vocabulary hash and free-form metadata such as the training stage).

Loading checks, in order, and raises ``CheckpointError`` with a clear message: the files
exist and parse (a truncated or corrupt file is named as such), the format and version,
the config against an expected one (naming every differing field), the tokenizer hash, and
the weights' names and shapes against the model built from the stored config.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig, config_differences
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.models.cosfly_vla.processing import ActionNormaliser

FORMAT = "cosfly-vla"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with the reason."""


def _tokenizer_hash(config: CosFlyVLAConfig) -> str | None:
    if config.backbone.kind != "tinyvl":
        return None
    from cosfly_policy.models.cosfly_vla.tokenizer import VOCAB_HASH

    return VOCAB_HASH


# ------------------------------------------------- the directory format, for every model


def write_checkpoint_dir(
    path: str | Path,
    state: dict[str, torch.Tensor],
    config: dict[str, Any],
    normaliser: dict[str, Any],
    tokenizer: str | None,
    metadata: dict[str, Any] | None = None,
    fmt: str = FORMAT,
) -> Path:
    """Write ``path/model.safetensors`` and ``path/config.json`` of format ``fmt``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    save_file(
        state,
        str(path / WEIGHTS_FILE),
        metadata={"format": fmt, "format_version": str(FORMAT_VERSION)},
    )
    doc = {
        "format": fmt,
        "format_version": FORMAT_VERSION,
        "config": config,
        "normaliser": normaliser,
        "tokenizer": tokenizer,
        "metadata": metadata or {},
    }
    tmp = path / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    tmp.replace(path / CONFIG_FILE)  # atomic: a reader never sees half a config
    return path


def copy_checkpoint(source: str | Path, dest: str | Path) -> Path:
    """Copy a checkpoint directory's two files so that no reader sees half of one: each goes
    through a temporary name, the weights first and the config (the one that says it is
    complete, as in ``write_checkpoint_dir``) last."""
    source, dest = _directory(source), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        tmp = dest / f".{name}.tmp"
        shutil.copy2(source / name, tmp)
        tmp.replace(dest / name)
    return dest


def is_complete(path: str | Path) -> bool:
    """Both files are there: a checkpoint folder written here is finished (its config is
    written last), so a resume may trust it."""
    return all((Path(path) / name).is_file() for name in (WEIGHTS_FILE, CONFIG_FILE))


def _directory(path: str | Path) -> Path:
    path = Path(path)
    if path.is_file() and path.name in (WEIGHTS_FILE, CONFIG_FILE):
        path = path.parent
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path}: no such directory")
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        if not (path / name).is_file():
            raise CheckpointError(f"checkpoint {path}: missing {name}")
    return path


def read_checkpoint_doc(path: str | Path, fmt: str = FORMAT) -> tuple[Path, dict[str, Any]]:
    """The checkpoint directory and its parsed config.json, format and version checked."""
    path = _directory(path)
    try:
        doc = json.loads((path / CONFIG_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path / CONFIG_FILE}: truncated or corrupt JSON ({exc})") from exc
    if doc.get("format") != fmt:
        raise CheckpointError(f"{path}: not a {fmt} checkpoint (format {doc.get('format')!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {doc.get('format_version')!r}, this code reads "
            f"{FORMAT_VERSION}"
        )
    return path, doc


def check_config(path: Path, stored: dict[str, Any], expected: dict[str, Any] | None) -> None:
    """Fail naming every field where the stored config differs from the expected one."""
    if expected is None:
        return
    diffs = config_differences(stored, expected)
    if diffs:
        raise CheckpointError(
            f"{path}: checkpoint config differs from the expected one in "
            f"{len(diffs)} field(s) (checkpoint vs expected): " + "; ".join(diffs)
        )


def check_tokenizer(path: Path, doc: dict[str, Any], current: str | None) -> None:
    if doc.get("tokenizer") != current:
        raise CheckpointError(
            f"{path}: tokenizer vocabulary {doc.get('tokenizer')!r} differs from this "
            f"code's {current!r}"
        )


def read_weights(path: Path, own: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The stored weights, checked to have exactly the names and shapes of ``own``."""
    try:
        state = load_file(str(path / WEIGHTS_FILE))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(
            f"{path / WEIGHTS_FILE}: truncated or corrupt safetensors file ({exc})"
        ) from exc
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: weights do not match the config: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    bad = [f"{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
           if state[k].shape != v.shape]  # fmt: skip
    if bad:
        raise CheckpointError(f"{path}: weight shapes differ: " + "; ".join(bad[:5]))
    return state


# ------------------------------------------------------------------------ CosFly-VLA


def save_checkpoint(model: CosFlyVLA, path: str | Path, metadata: dict[str, Any] | None = None):
    """Write ``path/model.safetensors`` and ``path/config.json``; returns the directory."""
    return write_checkpoint_dir(
        path,
        model.state_dict(),
        model.config.to_dict(),
        model.normaliser.to_dict(),
        _tokenizer_hash(model.config),
        metadata,
    )


def read_checkpoint_config(path: str | Path) -> tuple[CosFlyVLAConfig, dict[str, Any]]:
    """The stored config and the whole config.json document."""
    path, doc = read_checkpoint_doc(path)
    try:
        config = CosFlyVLAConfig.from_dict(doc["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config ({exc})") from exc
    return config, doc


def load_checkpoint(
    path: str | Path,
    expected: CosFlyVLAConfig | None = None,
    device: str | torch.device = "cpu",
) -> CosFlyVLA:
    """Build the model of the stored config and load its weights.

    ``expected``: the config the caller means to run; any differing field fails loudly."""
    path = _directory(path)
    config, doc = read_checkpoint_config(path)
    check_config(path, config.to_dict(), expected.to_dict() if expected is not None else None)
    check_tokenizer(path, doc, _tokenizer_hash(config))
    model = CosFlyVLA(config)
    model.load_state_dict(read_weights(path, model.state_dict()))
    model.normaliser = ActionNormaliser.from_dict(doc["normaliser"])
    model.metadata = dict(doc.get("metadata") or {})  # stage, step, serving hints
    return model.to(device)
