"""Map families: the statistics that make one kind of city differ from another.

``downtown`` is the seen family (dense tall blocks, the paper's Town10HD role); the three
unseen families differ in layout and occluder statistics (the Town01/03/05 role).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class FamilyParams:
    name: str
    blocks: tuple[int, int]  # blocks along x, y
    block_size: tuple[float, float]  # m, min/max edge of a block (sidewalk included)
    road_width: float  # m, kerb to kerb
    sidewalk_width: float  # m
    lots: tuple[int, int]  # min/max building lots along one block edge
    building_height: tuple[float, float]  # m
    building_fill: float  # probability that a lot holds a building (else a yard/plaza)
    setback: tuple[float, float]  # m between sidewalk and facade
    street_tree_spacing: float  # m between street trees (0: none)
    tree_prob: float  # probability of a tree at each slot
    yard_trees: int  # extra trees per empty lot
    pole_spacing: float  # m between lamp poles
    banner_prob: float  # probability that a road segment carries a banner across it
    shelters_per_block: float  # expected bus shelters per block
    parked_per_edge: float  # expected parked vehicles per block edge
    alley_prob: float  # probability that a block is split by a narrow alley
    palette: tuple[tuple[float, float, float], ...]  # facade colours
    street_tree_radius: tuple[float, float] = (1.3, 2.0)  # m, canopy radius of street trees
    # Per block side: the chance that one street side of a block is low-rise (its lots and
    # its kerb trees drawn from the low_* ranges below instead of the family's), so that a
    # walking line can have low houses and a row of broad kerb trees on its own side and
    # towers across the road. 0 draws nothing extra (the other families' layouts stay as
    # they were).
    low_side_prob: float = 0.0
    low_height: tuple[float, float] = (4.0, 10.0)  # m
    low_fill: float = 0.65
    low_setback: tuple[float, float] = (2.0, 8.0)  # m
    low_tree_spacing: float = 8.0  # m
    low_tree_prob: float = 0.85
    low_tree_radius: tuple[float, float] = (1.8, 3.4)  # m
    # m from the kerb: low-side trees stand in a verge, their canopy over the walking line
    low_tree_inset: tuple[float, float] = (0.6, 2.2)


DOWNTOWN_PALETTE = (
    (0.62, 0.60, 0.58),
    (0.55, 0.48, 0.42),
    (0.70, 0.66, 0.58),
    (0.45, 0.50, 0.56),
    (0.66, 0.52, 0.44),
    (0.52, 0.55, 0.52),
    (0.78, 0.74, 0.66),
)
HOUSE_PALETTE = (
    (0.85, 0.80, 0.68),
    (0.75, 0.55, 0.45),
    (0.90, 0.88, 0.82),
    (0.62, 0.68, 0.72),
    (0.80, 0.70, 0.50),
    (0.70, 0.45, 0.38),
)

FAMILIES: dict[str, FamilyParams] = {
    "downtown": FamilyParams(
        name="downtown",
        blocks=(4, 4),
        block_size=(46.0, 58.0),
        road_width=12.0,
        sidewalk_width=5.0,
        lots=(2, 3),
        building_height=(14.0, 55.0),
        building_fill=0.9,
        setback=(0.0, 1.5),
        street_tree_spacing=11.0,
        tree_prob=0.55,
        yard_trees=2,
        pole_spacing=18.0,
        banner_prob=0.35,
        shelters_per_block=1.0,
        parked_per_edge=2.2,
        alley_prob=0.0,
        palette=DOWNTOWN_PALETTE,
    ),
    "smalltown": FamilyParams(
        name="smalltown",
        blocks=(4, 4),
        block_size=(38.0, 48.0),
        road_width=9.0,
        sidewalk_width=3.5,
        lots=(2, 4),
        building_height=(5.0, 11.0),
        building_fill=0.7,
        setback=(1.5, 4.0),
        street_tree_spacing=8.0,
        tree_prob=0.75,
        yard_trees=3,
        pole_spacing=22.0,
        banner_prob=0.1,
        shelters_per_block=0.4,
        parked_per_edge=1.2,
        alley_prob=0.0,
        palette=HOUSE_PALETTE,
    ),
    "suburb": FamilyParams(
        name="suburb",
        blocks=(3, 3),
        block_size=(64.0, 76.0),
        road_width=16.0,
        sidewalk_width=4.0,
        lots=(2, 3),
        building_height=(4.0, 9.0),
        building_fill=0.6,
        setback=(5.0, 9.0),
        street_tree_spacing=7.5,
        tree_prob=0.9,
        yard_trees=2,
        pole_spacing=25.0,
        banner_prob=0.05,
        shelters_per_block=1.5,
        parked_per_edge=0.8,
        alley_prob=0.0,
        palette=HOUSE_PALETTE,
        street_tree_radius=(2.4, 3.4),  # broad avenue trees over the sidewalks
    ),
    "alleys": FamilyParams(
        name="alleys",
        blocks=(5, 5),
        block_size=(32.0, 40.0),
        road_width=8.0,
        sidewalk_width=3.0,
        lots=(2, 3),
        building_height=(10.0, 34.0),
        building_fill=0.95,
        setback=(0.0, 0.5),
        street_tree_spacing=12.0,
        tree_prob=0.3,
        yard_trees=1,
        pole_spacing=14.0,
        banner_prob=0.5,
        shelters_per_block=0.3,
        parked_per_edge=1.0,
        alley_prob=0.6,
        palette=DOWNTOWN_PALETTE,
    ),
}

# A training-only widening of the seen family: downtown's grid, roads and sidewalks, with
# the lots drawn from a wider range (low houses set back beside towers at the kerb, more
# yards, broader street trees), so that which side of the walking line is open varies
# within one map. It exists for the student's training data; no test suite uses it.
FAMILIES["downtown-mixed"] = replace(
    FAMILIES["downtown"],
    name="downtown-mixed",
    building_height=(5.0, 55.0),
    building_fill=0.7,
    setback=(0.0, 8.0),
    street_tree_spacing=9.0,
    tree_prob=0.75,
    street_tree_radius=(1.3, 3.2),
    palette=DOWNTOWN_PALETTE + HOUSE_PALETTE,
)

# A second training-only widening: downtown's grid, where each street side of a block is,
# by a coin flip, downtown's towers or a low-rise side (houses set back behind yards, a
# row of broad kerb trees). downtown-mixed mixes heights lot by lot, so some tall lot
# nearly always stands beside the walking line; here whole sides are low, which is the
# situation in which the follower has to choose the open side of the walking line
# (docs/model-card.md, "v19"). No test suite uses it.
FAMILIES["downtown-sides"] = replace(
    FAMILIES["downtown"],
    name="downtown-sides",
    low_side_prob=0.5,
    palette=DOWNTOWN_PALETTE + HOUSE_PALETTE,
)

SEEN_FAMILY = "downtown"
UNSEEN_FAMILIES = ("smalltown", "suburb", "alleys")
# A training-only family whose statistics are drawn afresh for every map (domain
# randomisation of the layout): grid, road and sidewalk widths, heights, fill, setbacks,
# tree rows and their canopies, street furniture and low-rise sides, each from a broad range
# of what a city block can be. Every fixed family's values fall inside these ranges, so on
# it a student sees layouts the downtown widenings never draw (narrow and wide streets,
# small and large blocks, low towns); no test suite uses it, and the test maps and routes
# stay unseen (docs/model-card.md, "v25").
RANDOM_FAMILY = "city-random"
TRAINING_FAMILIES = (SEEN_FAMILY, "downtown-mixed", "downtown-sides", RANDOM_FAMILY)


def draw_random_family(seed: int) -> FamilyParams:
    """The statistics of map ``seed`` of the randomised family; deterministic in the seed."""
    rng = np.random.default_rng(zlib.crc32(f"{RANDOM_FAMILY}:params:{seed}".encode()))

    def span(lo: float, hi: float, width: tuple[float, float]) -> tuple[float, float]:
        start = float(rng.uniform(lo, hi))
        return start, start + float(rng.uniform(*width))

    block_lo, block_hi = span(30.0, 66.0, (6.0, 14.0))
    blocks = 5 if block_hi < 44.0 else (3 if block_lo > 58.0 else 4)
    return FamilyParams(
        name=RANDOM_FAMILY,
        blocks=(blocks, blocks),
        block_size=(block_lo, block_hi),
        road_width=float(rng.uniform(7.0, 17.0)),
        sidewalk_width=float(rng.uniform(2.5, 5.5)),
        lots=(2, int(rng.integers(3, 5))),
        building_height=span(3.5, 16.0, (4.0, 42.0)),
        building_fill=float(rng.uniform(0.5, 0.97)),
        setback=span(0.0, 6.0, (0.5, 4.0)),
        street_tree_spacing=float(rng.uniform(7.0, 13.0)),
        tree_prob=float(rng.uniform(0.2, 0.95)),
        yard_trees=int(rng.integers(1, 4)),
        pole_spacing=float(rng.uniform(14.0, 26.0)),
        banner_prob=float(rng.uniform(0.0, 0.5)),
        shelters_per_block=float(rng.uniform(0.3, 1.5)),
        parked_per_edge=float(rng.uniform(0.6, 2.4)),
        alley_prob=float(rng.choice([0.0, rng.uniform(0.2, 0.6)])),
        palette=DOWNTOWN_PALETTE + HOUSE_PALETTE,
        street_tree_radius=span(1.2, 2.6, (0.5, 1.0)),
        low_side_prob=float(rng.choice([0.0, rng.uniform(0.2, 0.6)])),
    )


def family_names() -> list[str]:
    """All family names: the seen family, the unseen ones, then the training-only ones."""
    return [*FAMILIES, RANDOM_FAMILY]


def get_family(name: str) -> FamilyParams:
    """A fixed family's statistics (the randomised family's are per map: family_params)."""
    if name == RANDOM_FAMILY:
        raise ValueError(f"{name!r} draws its statistics per map: use family_params(name, seed)")
    if name not in FAMILIES:
        raise ValueError(f"unknown map family {name!r}; known: {', '.join(family_names())}")
    return FAMILIES[name]


def family_params(name: str, map_seed: int) -> FamilyParams:
    """The statistics map ``map_seed`` of family ``name`` is built from: the family's own,
    or, for the randomised family, those drawn for that map."""
    if name == RANDOM_FAMILY:
        return draw_random_family(map_seed)
    return get_family(name)
