"""Command-line pieces shared by ``cosfly-compare`` and ``cosfly-openloop``: table rows
given as ``LABEL=POLICY[,key=value...]`` and episode subsets as ``SUITE=ID,ID,...``."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def split_entry(text: str, policies: Sequence[str]) -> tuple[str, str, list[tuple[str, str]]]:
    """(label, policy, [(key, value), ...]) of one row; ValueError naming what is wrong."""
    label, sep, spec = text.partition("=")
    if not sep or not label.strip() or not spec:
        raise ValueError(f"entry {text!r}: expected LABEL=POLICY[,key=value...]")
    policy, *options = spec.split(",")
    if policy not in policies:
        raise ValueError(f"entry {text!r}: unknown policy {policy!r}; known: {', '.join(policies)}")
    return label.strip(), policy, [tuple(o.partition("=")[::2]) for o in options]


def parse_suites(items: Iterable[str]) -> dict[str, list[str]]:
    """``--suite SUITE=ID,ID,...`` arguments -> {suite: [episode ids]}."""
    suites: dict[str, list[str]] = {}
    for item in items:
        name, sep, ids = item.partition("=")
        wanted = [i for i in ids.split(",") if i]
        if not sep or not wanted:
            raise ValueError(f"--suite {item!r}: expected SUITE=ID,ID,...")
        suites[name] = wanted
    return suites
