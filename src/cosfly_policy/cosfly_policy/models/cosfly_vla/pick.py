"""Pick(h, <boi_tau>, <eoi_tau>): the final hidden states strictly between a span's
boundary tokens (paper eq. meta_query_extract)."""

from __future__ import annotations

import torch


def span_indices(input_ids: torch.Tensor, boi_id: int, eoi_id: int) -> torch.Tensor:
    """(B, L) token ids -> (B, M) positions strictly between the first ``boi_id`` and the
    next ``eoi_id`` of each row. Raises ValueError if a row lacks the pair, the pair is
    reversed, or the rows' spans differ in length."""
    is_boi, is_eoi = input_ids == boi_id, input_ids == eoi_id
    if not bool(is_boi.any(1).all()) or not bool(is_eoi.any(1).all()):
        raise ValueError(f"Pick: boundary tokens {boi_id}/{eoi_id} missing in some row")
    start = is_boi.int().argmax(1) + 1
    # first eoi at or after the span start
    positions = torch.arange(input_ids.shape[1], device=input_ids.device)
    after = is_eoi & (positions[None] >= start[:, None])
    if not bool(after.any(1).all()):
        raise ValueError(f"Pick: no {eoi_id} after {boi_id} in some row")
    end = after.int().argmax(1)
    lengths = end - start
    if bool((lengths != lengths[0]).any()) or int(lengths[0]) < 1:
        raise ValueError(f"Pick: span lengths differ or are empty: {lengths.tolist()}")
    return start[:, None] + torch.arange(int(lengths[0]), device=input_ids.device)[None]


def pick_span(hidden: torch.Tensor, input_ids: torch.Tensor, boi_id: int, eoi_id: int):
    """(B, L, d) hidden, (B, L) ids -> (B, M, d) the tagged span's hidden states."""
    idx = span_indices(input_ids, boi_id, eoi_id)
    return gather_positions(hidden, idx)


def gather_positions(hidden: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, L, d) hidden, (B, M) positions -> (B, M, d)."""
    return hidden.gather(1, idx[..., None].expand(-1, -1, hidden.shape[-1]))
