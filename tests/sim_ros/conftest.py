"""Fixtures for the sim bridge tests: short suite files written like the shipped ones."""

from __future__ import annotations

import pytest
from sim_ros_helpers import TINY_FRAMES, ShortSuite, cut_spec, short_specs


@pytest.fixture(scope="session")
def short_suite(tmp_path_factory) -> ShortSuite:
    """A suite file of two graded 30-frame episodes, written like the shipped suites."""
    from cosfly_sim.suites import SUITE_VERSION, Suite

    specs = short_specs(2)
    path = tmp_path_factory.mktemp("suite") / "short.json"
    Suite("short-test", SUITE_VERSION, specs).save(path)
    return ShortSuite(path=path, episode_ids=[s.episode_id for s in specs], specs=specs)


@pytest.fixture(scope="session")
def tiny_suite(short_suite, tmp_path_factory) -> ShortSuite:
    """The first short episode cut to 15 frames (2 executed steps): for the paced modes,
    whose wall time grows with the episode's sim time."""
    from cosfly_sim.suites import SUITE_VERSION, Suite

    spec = cut_spec(short_suite.specs[0], TINY_FRAMES)
    path = tmp_path_factory.mktemp("suite") / "tiny.json"
    Suite("tiny-test", SUITE_VERSION, [spec]).save(path)
    return ShortSuite(path=path, episode_ids=[spec.episode_id], specs=[spec])
