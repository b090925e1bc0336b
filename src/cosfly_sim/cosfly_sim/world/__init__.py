"""Procedural city maps: layout (pure numpy), PyBullet scene, sidewalk routes."""

from .families import FAMILIES, SEEN_FAMILY, UNSEEN_FAMILIES, family_names, get_family
from .layout import CityLayout, Prop, generate_layout
from .routes import RouteWalker, SidewalkGraph, sample_route, sidewalk_graph
from .scene import (
    GROUP_PEDESTRIAN,
    GROUP_TARGET,
    GROUP_UAV,
    GROUP_WORLD,
    RAY_MASK,
    HeightMap,
    Scene,
    build_scene,
)

__all__ = [
    "FAMILIES",
    "SEEN_FAMILY",
    "UNSEEN_FAMILIES",
    "family_names",
    "get_family",
    "CityLayout",
    "Prop",
    "generate_layout",
    "RouteWalker",
    "SidewalkGraph",
    "sample_route",
    "sidewalk_graph",
    "GROUP_PEDESTRIAN",
    "GROUP_TARGET",
    "GROUP_UAV",
    "GROUP_WORLD",
    "RAY_MASK",
    "HeightMap",
    "Scene",
    "build_scene",
]
