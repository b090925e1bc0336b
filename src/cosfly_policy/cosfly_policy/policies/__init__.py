"""The policy registry: ``make_policy(name, checkpoint=None, device="cpu", **kw)``.

Policies (all behind ``interface.Policy``):

- ``cosfly-vla``    CosFlyVLAPolicy (policies/cosfly_vla_policy.py), the CosFly-VLA model.
- ``openvla-style`` OpenVLAStylePolicy (policies/openvla_style.py), 256-bin action tokens.
- ``servo``         ServoPolicy (policies/servo.py), classical PID visual servo; no weights.
- ``pursuit``       PursuitPolicy (policies/pursuit.py), trail pursuit of the back-projected
                    target: CosFly-VLA's action prior on its own; no weights.
- ``expert``        cosfly_sim.expert_policy.ExpertPolicy, privileged (reads
                    ``Window.privileged``); imported lazily so cosfly_policy does not need
                    the simulator unless the expert is asked for.

Checkpoints (learned policies only):

- ``checkpoint=None``: the shipped default inside the package,
  ``cosfly_policy/checkpoints/default/`` for cosfly-vla and
  ``cosfly_policy/checkpoints/openvla-style/`` for openvla-style. If it is not there (no
  trained checkpoint shipped yet) the error is logged and, with the default
  ``fallback="error"``, ``MissingCheckpointError`` is raised; with ``fallback="random"``
  the policy runs an untrained, seeded random initialisation and says so in the log.
- ``checkpoint="random"``: an untrained model on purpose (tests, latency benchmarks).
- any other string or path: that checkpoint directory; a missing, truncated or
  mismatched one raises the checkpoint module's ``CheckpointError`` with the reason.

Other keywords go to the policy: ``seed`` (random init and flow noise), ``config`` (the
model config to build or to require of a checkpoint), and policy-specific ones such as
``think`` / ``flow_steps`` (cosfly-vla) or ``servo_config`` (servo).
"""

from __future__ import annotations

import logging
from importlib import resources
from pathlib import Path
from typing import Any

from cosfly_policy.interface import Policy

log = logging.getLogger(__name__)

POLICY_NAMES = ("cosfly-vla", "openvla-style", "servo", "pursuit", "expert")
RANDOM_CHECKPOINT = "random"
DEFAULT_CHECKPOINT_DIRS = {"cosfly-vla": "default", "openvla-style": "openvla-style"}


class MissingCheckpointError(FileNotFoundError):
    """The policy's shipped default checkpoint is not in this installation."""


def default_checkpoint(name: str) -> Path:
    """Where the package keeps the shipped checkpoint of a learned policy (may not exist)."""
    if name not in DEFAULT_CHECKPOINT_DIRS:
        raise ValueError(f"policy {name!r} has no checkpoint")
    root = Path(str(resources.files("cosfly_policy")))
    return root / "checkpoints" / DEFAULT_CHECKPOINT_DIRS[name]


def _resolve_checkpoint(name: str, checkpoint: str | Path | None, fallback: str) -> Path | None:
    """A checkpoint directory, or None for a random initialisation."""
    if fallback not in ("error", "random"):
        raise ValueError(f"fallback must be 'error' or 'random', got {fallback!r}")
    if checkpoint is not None and str(checkpoint) == RANDOM_CHECKPOINT:
        log.warning("%s: untrained random initialisation (checkpoint=%r)", name, RANDOM_CHECKPOINT)
        return None
    if checkpoint is not None and str(checkpoint) != "":
        return Path(checkpoint)
    path = default_checkpoint(name)
    if (path / "config.json").is_file():
        return path
    message = (
        f"{name}: no trained checkpoint is shipped at {path} (train one with cosfly-train, "
        f"pass checkpoint=PATH, or checkpoint={RANDOM_CHECKPOINT!r} for an untrained model)"
    )
    if fallback == "random":
        log.warning("%s; falling back to an untrained random initialisation", message)
        return None
    log.error(message)
    raise MissingCheckpointError(message)


def make_policy(
    name: str,
    checkpoint: str | Path | None = None,
    device: str = "cpu",
    fallback: str = "error",
    **kw: Any,
) -> Policy:
    """Build policy ``name`` (see the module docstring for checkpoints and keywords)."""
    if name == "servo":
        from cosfly_policy.policies.servo import ServoPolicy

        return ServoPolicy(kw.pop("servo_config", None), **kw)
    if name == "pursuit":
        from cosfly_policy.policies.pursuit import PursuitPolicy

        return PursuitPolicy(kw.pop("pursuit_config", None), **kw)
    if name == "expert":
        from cosfly_sim.expert_policy import ExpertPolicy

        return ExpertPolicy(**kw)
    if name == "cosfly-vla":
        from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy

        path = _resolve_checkpoint(name, checkpoint, fallback)
        return CosFlyVLAPolicy(checkpoint=path, device=device, **kw)
    if name == "openvla-style":
        from cosfly_policy.policies.openvla_style import (
            OpenVLAStyle,
            OpenVLAStyleConfig,
            OpenVLAStylePolicy,
            load_openvla_checkpoint,
        )

        path = _resolve_checkpoint(name, checkpoint, fallback)
        config = kw.pop("config", None)
        seed = int(kw.pop("seed", 0))
        prior_overrides = kw.pop("prior_overrides", ())
        residual_axes = kw.pop("residual_axes", None)
        if kw:
            raise TypeError(f"openvla-style: unexpected keyword(s) {sorted(kw)}")
        if path is not None:
            model = load_openvla_checkpoint(path, expected=config, device=device)
            log.info("openvla-style: loaded %s", path)
        else:
            import torch

            with torch.random.fork_rng(devices=[]):  # leave the caller's RNG alone
                torch.manual_seed(seed)
                model = OpenVLAStyle(config or OpenVLAStyleConfig())
        return OpenVLAStylePolicy(model, device=device, prior_overrides=prior_overrides,
                                  residual_axes=residual_axes)  # fmt: skip
    raise ValueError(f"unknown policy {name!r}; expected one of {', '.join(POLICY_NAMES)}")


__all__ = [
    "DEFAULT_CHECKPOINT_DIRS",
    "POLICY_NAMES",
    "RANDOM_CHECKPOINT",
    "MissingCheckpointError",
    "default_checkpoint",
    "make_policy",
]
