"""``cosfly-train rl`` configuration: one flat dataclass (so ``--set key=value`` works)."""

from __future__ import annotations

from dataclasses import dataclass

from cosfly_policy.rl.egfpo import EGFPOConfig, RewardConfig


@dataclass
class RLConfig:
    out_dir: str = "runs/rl"
    resume: bool = True  # continue from out_dir's latest checkpoint if there is one
    env: str = "sim"  # "sim" (CosFly-VLA in TrackingEnv) or "toy" (toy.py, no simulator)
    # --- policy
    init_checkpoint: str = ""  # SFT checkpoint dir; "" the shipped default; "random"
    model: str = "default"  # config of a "random" model: "default" or "tiny"
    flow_steps: int = 0  # Euler steps of the flow mean; 0 = the model's
    # --- episodes
    suite: str = "rl"  # shipped suite names or suite JSON paths, ','-separated
    split: str = "rl-train"  # EpisodeSpec.suite values to draw starts from, ','; "" = all
    difficulty: str = ""  # ','-separated grades to keep (e.g. "Medium,Hard"); "" = all
    # --- failure mining (mining.py): the share of each iteration's groups drawn in
    # proportion to failure scores, seeded from a cosfly-closedloop --json result file
    mining: float = 0.0
    mining_init: str = ""
    planned_frames: int = 0  # shorten episodes (0 = as in the suite)
    render: bool = True
    view: str = ""  # "WxH" (160x90, 320x180): render only what the model consumes; "" 640x360
    # --- the anchor: "expert" (the privileged expert's chunk) or "correction" (the
    # correction teacher over the policy's own prior, the labeller its residual learnt;
    # anchor_overrides: ';'-separated CorrectionConfig FIELD=VALUE, e.g. keep_prior_path=true)
    anchor: str = "expert"
    anchor_overrides: str = ""
    # --- EG-FPO
    iterations: int = 20
    groups_per_iteration: int = 4  # start conditions per iteration
    k: int = 4  # online trajectories per group (plus one expert anchor)
    sigma: float = 0.1  # std of the Gaussian proxy, normalised action units
    scored_rows: int = 0  # chunk rows in the proxy's log-prob: 0 all, 1 the executed delta
    lr: float = 1e-5
    epochs: int = 2
    minibatch: int = 64  # steps per gradient step
    max_grad_norm: float = 1.0
    clip: float = 0.2
    dual_clip: float = 3.0
    kl_limit: float = 0.02
    adv_eps: float = 1e-6
    # --- reward (eq. rl_reward)
    standoff_m: float = 28.0
    w_distance: float = 1.0
    w_iou: float = 0.5
    collision_penalty: float = -5.0
    success_bonus: float = 5.0
    # --- seeds and scale-out
    seed: int = 0
    ray: str = "off"  # "off", "local", or a cluster address ("auto", "ray://host:10001")
    workers: int = 2
    ray_num_cpus: int = 2  # local instance only
    worker_cpus: float = 1.0
    checkpoint_every: int = 1

    def egfpo(self) -> EGFPOConfig:
        return EGFPOConfig(self.clip, self.dual_clip, self.kl_limit, self.adv_eps)

    def reward(self) -> RewardConfig:
        return RewardConfig(
            self.standoff_m, self.w_distance, self.w_iou, self.collision_penalty,
            self.success_bonus,
        )  # fmt: skip

    def grades(self) -> list[str]:
        return comma_list(self.difficulty)

    def validate(self) -> None:
        if self.env not in ("sim", "toy"):
            raise ValueError(f"env: expected 'sim' or 'toy', got {self.env!r}")
        if self.k < 1 or self.groups_per_iteration < 1 or self.iterations < 0:
            raise ValueError("k and groups_per_iteration must be >= 1, iterations >= 0")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma}")
        if not 0 < self.clip < 1:
            raise ValueError(f"clip must be in (0, 1), got {self.clip}")
        from cosfly_policy.rl.rollout import ANCHORS

        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor: expected one of {ANCHORS}, got {self.anchor!r}")
        if self.anchor_overrides:
            if self.anchor != "correction":
                raise ValueError("anchor_overrides: settings of the correction anchor")
            correction_config(self.anchor_overrides)  # a ValueError names the bad field
        if self.scored_rows < 0:
            raise ValueError(
                f"scored_rows must be >= 0 (0: the whole chunk), got {self.scored_rows}"
            )
        if not 0.0 <= self.mining <= 1.0:
            raise ValueError(f"mining must be in [0, 1], got {self.mining}")
        bad = set(self.grades()) - {"Easy", "Medium", "Hard"}
        if bad:
            raise ValueError(f"difficulty: unknown grades {sorted(bad)}; use Easy, Medium, Hard")
        if self.view:
            from cosfly_policy.runner import parse_view

            parse_view(self.view)  # a ValueError names the bad view
        if 0 < self.dual_clip <= 1:
            raise ValueError(f"dual_clip must be > 1 (or 0 for off), got {self.dual_clip}")


def comma_list(text: str) -> list[str]:
    """ "a, b,,c" -> ["a", "b", "c"] (the suite, split and difficulty fields)."""
    return [item.strip() for item in text.split(",") if item.strip()]


def correction_config(overrides: str):
    """The correction anchor's CorrectionConfig (cosfly_sim/correction.py) from
    ``anchor_overrides``: ';'-separated FIELD=VALUE items."""
    from cosfly_sim.correction import CorrectionConfig

    return CorrectionConfig().with_overrides([i.strip() for i in overrides.split(";") if i.strip()])


# Fields that may change between a run and its resumption without changing its meaning.
RESUMABLE_CHANGES = {"out_dir", "resume", "iterations", "ray", "workers", "ray_num_cpus",
                     "worker_cpus", "checkpoint_every"}  # fmt: skip
