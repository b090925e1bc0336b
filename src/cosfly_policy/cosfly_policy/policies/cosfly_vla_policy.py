"""CosFlyVLAPolicy: the CosFly-VLA model behind interface.Policy (policy id 'cosfly-vla')."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from cosfly_sim.limits import BOX_GRID

from cosfly_policy.interface import Prediction, Window
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig, ProcessingConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.models.cosfly_vla.processing import PriorInputs, chunk_to_wire, process_window
from cosfly_policy.policies.pursuit import PursuitConfig, PursuitPrior

log = logging.getLogger(__name__)


def action_prior(
    processing: ProcessingConfig,
    metadata: dict,
    prior_config: PursuitConfig | None = None,
    prior_overrides: Iterable[str] = (),
) -> PursuitPrior | None:
    """The trail-pursuit prior a model with this processing reads (its chunk, or only its
    target estimate), or None; its geometry from ``prior_config``, else the checkpoint
    metadata's ``prior_config`` fields over ``PursuitConfig()``'s defaults, with
    ``prior_overrides`` (``FIELD=VALUE``) applied. ValueError: overrides of no prior."""
    overrides = list(prior_overrides)
    if processing.prior != "pursuit" and not processing.target_features:
        if overrides:
            raise ValueError("this model reads no pursuit prior to override")
        return None
    if prior_config is None:
        prior_config = PursuitConfig(**metadata.get("prior_config", {}))
    return PursuitPrior(prior_config.with_overrides(overrides))


def served_axes(metadata: dict, residual_axes: Sequence[float] | None = None) -> torch.Tensor:
    """(4,) the factor of each residual axis (forward, left, up, yaw in the heading frame)
    it is served with: ``residual_axes``, else the checkpoint metadata's, else all 1.
    ValueError: not four finite numbers."""
    axes = residual_axes if residual_axes is not None else metadata.get("residual_axes")
    values = torch.ones(4) if axes is None else torch.tensor([float(v) for v in axes])
    if values.shape != (4,) or not torch.isfinite(values).all():
        raise ValueError(f"residual_axes: expected 4 finite factors, got {list(axes)}")
    return values


def confidence_gain(answer: torch.Tensor, draws: torch.Tensor, c: float) -> torch.Tensor:
    """answer (H_a, 4), draws (K, H_a, 4) in model units -> (4,) gain per axis in [0, 1]:
    m^2 / (m^2 + c v) with m^2 the answer's mean square and v the draws' mean variance over
    the chunk (1 where both are 0)."""
    m2 = answer.pow(2).mean(0)
    v = draws.var(0, unbiased=True).mean(0)
    den = m2 + c * v
    return torch.where(den > 0, m2 / den.clamp_min(1e-12), torch.ones_like(m2))


def read_prior(
    prior: PursuitPrior | None, window: Window, processing: ProcessingConfig, horizon: int
) -> PriorInputs | None:
    """Advance the prior's track with this window; what the model reads of it."""
    if prior is None:
        return None
    prior.update(window)
    est = prior.target_estimate(window.stamp)
    if est is None:
        return PriorInputs.empty()
    if processing.prior == "pursuit":
        chunk = prior.chunk(window).astype(np.float64)
    else:
        chunk = np.zeros((horizon, 4))
    return PriorInputs(chunk, est[0], est[1], float(est[2]), True)


class CosFlyVLAPolicy:
    """Answers one decision per ``predict`` with the CosFly-VLA model.

    checkpoint:  a checkpoint directory (checkpoint.py); None builds ``config`` (default:
                 CosFlyVLAConfig()) with a random initialisation from ``seed``.
    config:      with a checkpoint, the config it must have (None: whatever it stores).
    device:      torch device string.
    seed:        seeds the random init and the flow noise; ``reset`` restarts the noise
                 stream, so an episode replays identically.
    think:       greedily generate a <think> block before the meta-query spans.
    flow_source: "noise" samples the chunk from x0 ~ N(0, I) (the paper's inference);
                 "mean" integrates from x0 = 0, the deterministic flow mean that RL
                 (EG-FPO) optimises; None (default): what the checkpoint's metadata
                 asks for (RL exports "mean", so RL-tuned checkpoints are served as they
                 were trained), else "noise".
    residual_scale: with an action prior, the chunk flown is prior + scale x the flow
                 expert's residual; None (default): the checkpoint metadata's
                 ``residual_scale``, else 1. 0 flies the prior alone (the ablation floor).
    residual_axes: with an action prior, a factor per residual axis (forward, left, up,
                 yaw in the heading frame) on top of ``residual_scale``; None (default):
                 the checkpoint metadata's ``residual_axes``, else all 1 (v23: 0, 1, 0, 0
                 serves the sideways move alone).
    flow_steps:  Euler steps of the flow expert; None (default): the checkpoint
                 metadata's ``flow_steps``, else the model config's (8). From x0 = 0, one
                 step answers the velocity at (0, t = 0), i.e. the regression mean of the
                 labels; more steps follow the flow from the prior's mode.
    confidence_gate: c >= 0 of the confidence gate on the residual: each axis is scaled by
                 m^2 / (m^2 + c v), m^2 the served answer's mean square over the chunk and v
                 the mean variance of ``gate_draws`` chunks drawn from noise on the same
                 pass (``gate_steps`` Euler steps each), so the flow's own spread pulls an
                 unsure residual back to the prior; 0 is off. None (default): the checkpoint
                 metadata's ``confidence_gate``, else 0.
    prior_config: the action prior's geometry (stand-off, view elevation, ...); None
                 (default): the checkpoint metadata's ``prior_config`` fields over
                 ``PursuitConfig()``'s defaults.
    num_threads: if set, ``torch.set_num_threads`` for this process. On a 2-core machine
                 shared with the simulator, 1 thread is much faster than 2: two OpenMP
                 threads competing with other busy processes stall at every barrier
                 (measured: p50 41 ms with 1 thread vs 227 ms with 2 under load ~5).
    """

    name = "cosfly-vla"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        config: CosFlyVLAConfig | None = None,
        device: str = "cpu",
        seed: int = 0,
        think: bool = False,
        max_think_tokens: int = 64,
        flow_steps: int | None = None,
        num_threads: int | None = None,
        flow_source: str | None = None,
        residual_scale: float | None = None,
        prior_config: PursuitConfig | None = None,
        prior_overrides: Iterable[str] = (),
        residual_axes: Sequence[float] | None = None,
        confidence_gate: float | None = None,
        gate_draws: int | None = None,
        gate_steps: int | None = None,
    ) -> None:
        if flow_source not in (None, "noise", "mean"):
            raise ValueError(f"flow_source: expected 'noise' or 'mean', got {flow_source!r}")
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        self.device = torch.device(device)
        self.seed = seed
        self.think = think
        self.max_think_tokens = max_think_tokens
        if checkpoint is not None:
            self.model = load_checkpoint(checkpoint, expected=config, device=self.device)
        else:
            with torch.random.fork_rng(devices=[]):  # leave the caller's RNG alone
                torch.manual_seed(seed)
                self.model = CosFlyVLA(config or CosFlyVLAConfig()).to(self.device)
            log.info("cosfly-vla: random init (seed %d), no checkpoint", seed)
        self.model.eval()
        self.flow_source = flow_source or self.model.metadata.get("flow_source", "noise")
        if residual_scale is None:
            residual_scale = float(self.model.metadata.get("residual_scale", 1.0))
        self.residual_scale = float(residual_scale)
        self.residual_axes = served_axes(self.model.metadata, residual_axes)
        if flow_steps is None:  # a checkpoint may be served at another count than trained
            flow_steps = self.model.metadata.get(
                "flow_steps", self.model.config.action_expert.flow_steps
            )
        self.flow_steps = int(flow_steps)
        if self.flow_steps < 1:
            raise ValueError(f"flow_steps: expected at least 1, got {flow_steps}")
        if checkpoint is not None:
            log.info("cosfly-vla: loaded %s (flow_source %s, %d flow step(s), residual x%g)",
                     checkpoint, self.flow_source, self.flow_steps, self.residual_scale)  # fmt: skip
        meta = self.model.metadata
        self.confidence_gate = float(
            meta.get("confidence_gate", 0.0) if confidence_gate is None else confidence_gate
        )
        self.gate_draws = int(meta.get("gate_draws", 8) if gate_draws is None else gate_draws)
        self.gate_steps = int(meta.get("gate_steps", 4) if gate_steps is None else gate_steps)
        if not (np.isfinite(self.confidence_gate) and self.confidence_gate >= 0):
            raise ValueError(f"confidence_gate: expected c >= 0, got {confidence_gate}")
        if self.confidence_gate > 0 and (self.gate_draws < 2 or self.gate_steps < 1):
            raise ValueError(f"gate_draws >= 2 and gate_steps >= 1 expected, got "
                             f"{self.gate_draws}, {self.gate_steps}")  # fmt: skip
        self.generator = torch.Generator(self.device)
        self.prior = action_prior(self.config.processing, self.model.metadata, prior_config,
                                  prior_overrides)  # fmt: skip
        self.reset()

    @property
    def config(self) -> CosFlyVLAConfig:
        return self.model.config

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    def reset(self) -> None:
        self.generator.manual_seed(self.seed)
        if self.prior is not None:
            self.prior.reset()

    def residual_gain(self) -> float | torch.Tensor:
        """What the served chunk multiplies the model's normalised answer by: 1 without a
        prior, else ``residual_scale`` times the per-axis ``residual_axes`` (4,)."""
        if self.config.processing.prior == "none":
            return 1.0
        return self.residual_scale * self.residual_axes.to(self.device)

    def prior_inputs(self, window: Window) -> PriorInputs | None:
        """Advance the prior's track with this window; what the model reads of it."""
        horizon = self.config.action_expert.horizon
        return read_prior(self.prior, window, self.config.processing, horizon)

    def predict(self, window: Window) -> Prediction:
        """Raises ValueError on a malformed window (callers hold); a non-finite model answer
        becomes a hold here."""
        start = time.perf_counter()
        prior = self.prior_inputs(window)
        inputs = process_window(window, self.config.processing, self.config.scales, prior)
        out = self.model.sample(
            inputs,
            steps=self.flow_steps,
            x0=self.model.flow_start(1, self.flow_source),
            generator=self.generator,
            think=self.think,
            max_think_tokens=self.max_think_tokens,
            draws=self.gate_draws if self.confidence_gate > 0 else 0,
            draw_steps=self.gate_steps,
        )
        chunk = out.chunk[0]
        extra: dict = {"model_ms": (time.perf_counter() - start) * 1000.0, "prior": prior}
        if out.draws is not None:
            gain = confidence_gain(chunk, out.draws[0], self.confidence_gate)
            chunk = chunk * gain
            extra["gate"] = gain.cpu().numpy()
        if out.think_ids is not None:
            extra["think"] = self.model.backbone.decode(out.think_ids[0])
        pred = Prediction(
            box=(out.box[0].cpu().numpy() * BOX_GRID).astype(np.float32),
            visibility=float(out.visibility[0]),
            chunk=chunk_to_wire(
                chunk * self.residual_gain(),
                window.poses[-1],
                self.config.processing,
                prior,
                self.model.normaliser,
            ),  # fmt: skip
            extra=extra,
        )
        if not pred.is_finite():
            log.warning("cosfly-vla: non-finite model output at step %d, holding", window.step)
            return Prediction.hold("non-finite model output")
        return pred
