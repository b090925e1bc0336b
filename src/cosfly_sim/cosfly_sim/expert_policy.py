"""The privileged expert as a ``cosfly_policy.interface.Policy``.

It does no perception: it answers with the simulator's own expert chunk, read from
``Window.privileged``. Two sources are understood (the first one present wins):

- ``privileged["expert_chunk"]``: (H_a, 4) chunk already computed by the simulator. The sim
  bridge publishes it on ``/cosfly/sim/expert_chunk`` (see ``privileged_from_chunk_msg`` in
  ``expert_node``); the expert node and the tracker's ``policy:=expert`` use this.
- ``privileged["env"]``: a live TrackingEnv in the same process (data pipeline, RL): the
  chunk is ``env.expert_chunk()`` at the current decision.

Optional keys: ``truth_bbox`` (4,) and ``truth_visible`` (bool) of the newest frame, which
become the prediction's box and visibility; without them the last history box is repeated.
"""

from __future__ import annotations

import numpy as np
from cosfly_policy.interface import Prediction, Window

from cosfly_sim.limits import ACTION_HORIZON

PRIVILEGED_CHUNK = "expert_chunk"
PRIVILEGED_ENV = "env"
PRIVILEGED_BOX = "truth_bbox"
PRIVILEGED_VISIBLE = "truth_visible"


class ExpertPolicy:
    """Policy id "expert": flies the privileged planner's chunk."""

    name = "expert"

    def reset(self) -> None:
        """The expert keeps no state of its own between decisions."""

    def predict(self, window: Window) -> Prediction:
        priv = window.privileged or {}
        if PRIVILEGED_CHUNK in priv:
            chunk = np.asarray(priv[PRIVILEGED_CHUNK], dtype=np.float32)
        elif PRIVILEGED_ENV in priv:
            chunk = np.asarray(priv[PRIVILEGED_ENV].expert_chunk(), dtype=np.float32)
        else:
            raise ValueError(
                "ExpertPolicy needs window.privileged['expert_chunk'] or ['env'] "
                "(the simulator's privileged state)"
            )
        if chunk.shape != (ACTION_HORIZON, 4):
            raise ValueError(f"expert_chunk: expected ({ACTION_HORIZON}, 4), got {chunk.shape}")
        if PRIVILEGED_BOX in priv:
            box = np.asarray(priv[PRIVILEGED_BOX], dtype=np.float32).reshape(4)
        elif len(window.boxes):
            box = np.asarray(window.boxes[-1], dtype=np.float32)
        else:
            box = np.zeros(4, np.float32)
        if PRIVILEGED_VISIBLE in priv:
            visibility = float(bool(priv[PRIVILEGED_VISIBLE]))
        elif len(window.visible):
            visibility = float(bool(window.visible[-1]))
        else:
            visibility = 0.0
        return Prediction(box=box, visibility=visibility, chunk=chunk, extra={"source": "expert"})
