"""The shipped suites and suite validation."""

from __future__ import annotations

import copy
import json
from collections import Counter

import numpy as np
import pytest
from cosfly_sim.episode import EpisodeSpec, grade
from cosfly_sim.suite_cli import main as suite_main
from cosfly_sim.suites import load_suite, shipped_path, suite_problems, validate_suite
from cosfly_sim.world.families import SEEN_FAMILY, UNSEEN_FAMILIES


@pytest.fixture(scope="module")
def seen():
    return load_suite("seen-test")


@pytest.fixture(scope="module")
def unseen():
    return load_suite("unseen-test")


def check_grades(episodes):
    for ep in episodes:
        assert ep.occ_rate <= 0.70, ep.episode_id
        assert ep.difficulty == grade(ep.occ_rate), ep.episode_id
        if ep.difficulty == "Easy":
            assert ep.occ_rate < 0.05
        elif ep.difficulty == "Medium":
            assert 0.05 <= ep.occ_rate < 0.20
        else:
            assert ep.occ_rate >= 0.20
        assert 0 <= ep.occ_streak_s <= ep.planned_frames * 0.5
        assert ep.expert_path is not None and ep.expert_path.shape == (ep.planned_frames, 4)
        assert 1.0 <= ep.target_speed <= 1.6 and ep.prompt.startswith(
            "Follow the pedestrian in the "
        )


def test_seen_test_counts_and_grades(seen):
    assert len(seen.episodes) == 100
    assert Counter(ep.difficulty for ep in seen.episodes) == {"Easy": 34, "Medium": 33, "Hard": 33}
    assert {ep.map_family for ep in seen.episodes} == {SEEN_FAMILY}
    assert {ep.suite for ep in seen.episodes} == {"seen-test"}
    assert len(set(seen.ids())) == 100
    check_grades(seen.episodes)


def test_unseen_test_counts_and_grades(unseen):
    assert len(unseen.episodes) == 90
    counts = Counter((ep.map_family, ep.difficulty) for ep in unseen.episodes)
    assert counts == {(f, g): 10 for f in UNSEEN_FAMILIES for g in ("Easy", "Medium", "Hard")}
    assert SEEN_FAMILY not in {ep.map_family for ep in unseen.episodes}
    check_grades(unseen.episodes)


def test_unseen_val_is_a_disjoint_development_split(unseen):
    val = load_suite("unseen-val")
    assert validate_suite("unseen-val") == []
    counts = Counter((ep.map_family, ep.difficulty) for ep in val.episodes)
    assert counts == {(f, g): 8 for f in UNSEEN_FAMILIES for g in ("Easy", "Medium", "Hard")}
    check_grades(val.episodes)
    # Tuning on it must leave unseen-test untouched: no shared map and no shared seed.
    assert not {ep.map_seed for ep in val.episodes} & {ep.map_seed for ep in unseen.episodes}
    assert not {ep.seed for ep in val.episodes} & {ep.seed for ep in unseen.episodes}


def test_train_and_rl_suites_are_valid_and_use_seen_maps():
    for name in ("train", "rl"):
        assert validate_suite(name) == []
        suite = load_suite(name)
        assert suite.episodes and {ep.map_family for ep in suite.episodes} == {SEEN_FAMILY}
        check_grades(suite.episodes)
    rl = load_suite("rl")
    assert rl.split("rl-train") and rl.split("rl-test")
    assert len({ep.map_seed for ep in rl.episodes}) == 11


def test_shipped_suites_validate(seen):
    for name in ("seen-test", "unseen-test"):
        assert validate_suite(name) == []
    ep = seen.episodes[3]
    assert seen.get(ep.episode_id) is ep
    with pytest.raises(KeyError):
        seen.get("no-such-episode")
    again = EpisodeSpec.from_dict(json.loads(json.dumps(ep.to_dict())))
    assert again == ep and np.allclose(again.expert_path, ep.expert_path)


def test_validation_names_episode_and_field(tmp_path):
    data = json.loads(shipped_path("seen-test").read_text())
    bad = copy.deepcopy(data)
    bad["episodes"][2]["target_speed"] = float("nan")
    bad["episodes"][5]["route"] = [[0.0, 0.0]]
    bad["episodes"][7]["difficulty"] = "Easy" if bad["episodes"][7]["occ_rate"] >= 0.05 else "Hard"
    del bad["episodes"][9]["start_pose"]
    bad["episodes"][11]["episode_id"] = bad["episodes"][12]["episode_id"]
    problems = suite_problems(bad)
    ids = [bad["episodes"][i]["episode_id"] for i in (2, 5, 7, 9, 12)]
    for eid, field in zip(
        ids, ("target_speed", "route", "difficulty", "start_pose", "episode_id"), strict=True
    ):
        assert any(p.startswith(f"{eid}: {field}:") for p in problems), (eid, field, problems)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    assert validate_suite(path) == problems or len(validate_suite(path)) == len(problems)
    with pytest.raises(ValueError, match="target_speed"):
        load_suite(path)
    assert suite_main(["validate", str(path)]) == 1
    assert suite_main(["validate", "seen-test"]) == 0


def test_cli_families(capsys):
    assert suite_main(["families"]) == 0
    assert (
        capsys.readouterr().out.strip()
        == "downtown,smalltown,suburb,alleys,downtown-mixed,downtown-sides,city-random"
    )


def test_cli_generate_grades_and_writes_a_valid_suite(tmp_path):
    out = tmp_path / "tiny.json"
    args = ["generate", "--family", "suburb", "--seeds", "0:1", "--out", str(out), "--workers", "1"]
    assert suite_main(args) == 0
    assert validate_suite(out) == []
    suite = load_suite(out)
    assert len(suite.episodes) == 1
    ep = suite.episodes[0]
    assert ep.map_family == "suburb" and ep.difficulty == grade(ep.occ_rate)
    assert suite_main(["show", str(out), "--episodes"]) == 0
    assert suite_main(["generate", "--family", "nowhere", "--seeds", "0:1", "--out", str(out)]) == 2


def test_shipped_episode_regenerates_from_its_seed(seen):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import grade_candidate

    ep = seen.by_grade()["Medium"][0]
    env = TrackingEnv(render=False)
    try:
        again = grade_candidate(
            env, "seen-test", ep.map_family, ep.map_seed, ep.seed, ep.planned_frames
        ).spec
    finally:
        env.close()
    assert again.route == ep.route and again.start_pose == ep.start_pose
    assert (again.difficulty, again.occ_rate, again.occ_streak_s) == (
        ep.difficulty,
        ep.occ_rate,
        ep.occ_streak_s,
    )
    assert again.prompt == ep.prompt


def building_heights(layout) -> np.ndarray:
    return np.array([p.parts[0].size[2] * 2 for p in layout.props if p.kind == "building"])


def test_train_mixed_widens_the_seen_grid_and_stays_off_the_test_maps(seen, unseen):
    from cosfly_sim.world.layout import generate_layout

    assert validate_suite("train-mixed") == []
    mixed = load_suite("train-mixed")
    assert {ep.map_family for ep in mixed.episodes} == {"downtown-mixed"}
    check_grades(mixed.episodes)
    test_maps = {(ep.map_family, ep.map_seed) for ep in [*seen.episodes, *unseen.episodes]}
    assert not {(ep.map_family, ep.map_seed) for ep in mixed.episodes} & test_maps
    # The same grid as downtown, with low houses beside the towers and more open lots.
    town, wide = generate_layout("downtown", 300), generate_layout("downtown-mixed", 300)
    assert len(wide.blocks) == len(town.blocks)
    assert wide.params.road_width == town.params.road_width
    low_town, low_wide = (float(np.mean(building_heights(x) < 12.0)) for x in (town, wide))
    assert low_town == 0.0 and low_wide > 0.3
    assert building_heights(wide).max() > 30.0
    assert len(building_heights(wide)) < len(building_heights(town))


def test_train_sides_lowers_whole_street_sides_of_the_seen_grid(seen, unseen):
    from cosfly_sim.world.layout import generate_layout

    assert validate_suite("train-sides") == []
    sides = load_suite("train-sides")
    assert {ep.map_family for ep in sides.episodes} == {"downtown-sides"}
    check_grades(sides.episodes)
    test_maps = {(ep.map_family, ep.map_seed) for ep in [*seen.episodes, *unseen.episodes]}
    assert not {(ep.map_family, ep.map_seed) for ep in sides.episodes} & test_maps
    layout = generate_layout("downtown-sides", 400)
    assert generate_layout("downtown", 400).low_sides == {}
    low_count = sum(len(low) for low in layout.low_sides.values())
    assert 0 < low_count < 4 * len(layout.blocks)  # both kinds of side occur
    buildings = [p for p in layout.props if p.kind == "building"]
    near_low, near_tall = [], []
    for index, block in layout.blocks.items():
        low = layout.low_sides[index]
        # How far each building's facade stands from each street side of its block: a
        # lot on that side leaves at most sidewalk + setback (13 m); a lot behind it at
        # least sidewalk + 9 m of lot (14 m).
        for b in buildings:
            x, y = b.position[:2]
            if not (block.x0 < x < block.x1 and block.y0 < y < block.y1):
                continue
            hx, hy, half_height = b.parts[0].size
            gaps = {
                0: y - hy - block.y0,
                1: block.x1 - x - hx,
                2: block.y1 - y - hy,
                3: x - hx - block.x0,
            }
            for edge, gap in gaps.items():
                if gap < 13.5:
                    (near_low if edge in low else near_tall).append(2 * half_height)
    lo, hi = layout.params.low_height
    assert near_low and max(near_low) <= hi + 1e-6
    assert max(near_tall) > hi  # towers stand on the other sides


def test_train_random_draws_each_maps_statistics_and_stays_off_the_test_maps(seen, unseen):
    from cosfly_sim.world.families import (
        FAMILIES,
        RANDOM_FAMILY,
        draw_random_family,
        get_family,
    )
    from cosfly_sim.world.layout import generate_layout

    assert validate_suite("train-random") == []
    rand = load_suite("train-random")
    assert {ep.map_family for ep in rand.episodes} == {RANDOM_FAMILY}
    check_grades(rand.episodes)
    assert len({ep.map_seed for ep in rand.episodes}) >= 16
    test_maps = {ep.map_seed for ep in [*seen.episodes, *unseen.episodes]}
    assert not {ep.map_seed for ep in rand.episodes} & test_maps
    # The same map seed draws the same statistics and the same layout; others differ.
    assert draw_random_family(500) == draw_random_family(500)
    one, again = generate_layout(RANDOM_FAMILY, 500), generate_layout(RANDOM_FAMILY, 500)
    assert [p.position for p in one.props] == [p.position for p in again.props]
    assert one.params == draw_random_family(500)
    drawn = [draw_random_family(seed) for seed in range(500, 524)]
    roads = np.array([p.road_width for p in drawn])
    tall = np.array([p.building_height[1] for p in drawn])
    assert roads.max() - roads.min() > 5.0 and tall.max() - tall.min() > 20.0
    assert {p.blocks for p in drawn} == {(3, 3), (4, 4), (5, 5)}
    with pytest.raises(ValueError, match="per map"):
        get_family(RANDOM_FAMILY)
    # Its draws reach past every fixed family's road widths and tallest buildings.
    many = [draw_random_family(seed) for seed in range(1000)]
    fixed = list(FAMILIES.values())
    assert min(p.road_width for p in many) <= min(f.road_width for f in fixed)
    assert max(p.road_width for p in many) >= max(f.road_width for f in fixed)
    assert max(p.building_height[1] for p in many) >= max(f.building_height[1] for f in fixed)
    # Blocks fit the layout: the drawn block edges are the blocks' sizes.
    widths = [b.x1 - b.x0 for b in one.blocks.values()]
    lo, hi = one.params.block_size
    assert lo - 1e-9 <= min(widths) and max(widths) <= hi + 1e-9
