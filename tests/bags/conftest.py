"""Fixtures of the bag tests."""

from __future__ import annotations

import pytest
from bag_samples import sample_messages


@pytest.fixture
def samples() -> dict[str, object]:
    return sample_messages()
