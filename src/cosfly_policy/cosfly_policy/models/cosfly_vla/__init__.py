"""CosFly-VLA (paper section 4.2): a vision-language backbone with three boundary-tagged
meta-query spans routed to a DiT rectified-flow action expert, a box head and a
visibility head.

Modules: configuration (dataclass configs), backbone (the backbone interface), tinyvl (the
CPU default backbone), tokenizer (TinyVL's vocabulary), processing (the one wire <-> model
unit conversion), pick / connector / action_expert / heads / losses, modeling (CosFlyVLA),
checkpoint (safetensors + JSON config).
"""

from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA, ModelOutput

__all__ = ["CosFlyVLA", "CosFlyVLAConfig", "ModelOutput"]
