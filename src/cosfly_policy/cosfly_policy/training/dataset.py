"""JSONL samples -> model batches, with bad input reported by file and line.

Reading a JSONL file never stops silently: a malformed line (bad JSON, a missing field, a
wrong shape) is either raised as ``DataError("<file>:<line>: why")`` (``strict``) or
skipped, logged with its file and line, and counted (``JsonlReport``). At batch time a
sample whose image file is missing or corrupt is skipped the same way and counted in
``SampleDataset.skipped`` (the trainer writes the counts to its loss log).

Frames are decoded from the stored lossless PNGs and go through
``processing.process_window``, the function the tracker runs on live 640x360 frames, so the
model tensors are identical (tests/training checks it).
"""

from __future__ import annotations

import json
import logging
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cosfly_sim.limits import ACTION_HORIZON, HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH
from PIL import Image, UnidentifiedImageError

from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import (
    ModelInputs,
    Targets,
    collate,
    collate_targets,
    make_targets,
    process_window,
)

log = logging.getLogger(__name__)

REQUIRED_FIELDS = ("images", "messages", "task", "source", "extra")
WINDOW_EXTRA = {"poses": (HISTORY_FRAMES, 4), "boxes": (HISTORY_FRAMES - 1, 4),
                "visible": (HISTORY_FRAMES - 1,)}  # fmt: skip
TRACK_EXTRA = {"box": (4,), "chunk": (ACTION_HORIZON, 4)}


class DataError(ValueError):
    """Unusable training data; the message names the file (and line)."""


@dataclass
class Sample:
    where: str  # "<file>:<line>"
    row: dict


@dataclass
class JsonlReport:
    path: str
    lines: int = 0
    kept: int = 0
    problems: list[str] = field(default_factory=list)


def _check_row(row: object, kind: str) -> str:
    """'' if ``row`` is a well-formed sample of ``kind`` ('track', 'cot', 'cpt'), else why."""
    if not isinstance(row, dict):
        return f"expected a JSON object, got {type(row).__name__}"
    missing = [f for f in REQUIRED_FIELDS if f not in row]
    if missing:
        return f"missing field(s) {', '.join(missing)}"
    images, extra = row["images"], row["extra"]
    if not isinstance(images, list) or len(images) != HISTORY_FRAMES:
        return f"images: expected a list of {HISTORY_FRAMES} paths"
    if not all(isinstance(p, str) and p for p in images):
        return "images: every entry must be a non-empty path"
    if not isinstance(extra, dict):
        return "extra: expected an object"
    shapes = dict(WINDOW_EXTRA, **(TRACK_EXTRA if kind != "cpt" else {}))
    for name, shape in shapes.items():
        try:
            value = np.asarray(extra[name], np.float64)
        except KeyError:
            return f"extra.{name}: missing"
        except (TypeError, ValueError):
            return f"extra.{name}: not numeric"
        if value.shape != shape or not np.all(np.isfinite(value)):
            return f"extra.{name}: expected finite {shape}, got {value.shape}"
    if not isinstance(extra.get("prompt" if kind != "cpt" else "question"), str):
        return "extra.prompt/question: missing"
    if kind != "cpt" and not isinstance(extra.get("visible_now"), bool):
        return "extra.visible_now: expected true/false"
    if kind == "cot" and not isinstance(extra.get("think"), str):
        return "extra.think: missing reasoning trace"
    if kind == "cpt" and not isinstance(extra.get("answer"), str):
        return "extra.answer: missing"
    return ""


def read_jsonl(path: Path, kind: str, strict: bool = False) -> tuple[list[Sample], JsonlReport]:
    """Parse and validate every line of ``path``; see the module docstring for errors."""
    path = Path(path)
    report = JsonlReport(str(path))
    if not path.is_file():
        raise DataError(f"{path}: no such sample file (run `cosfly-train data` first)")
    samples = []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for number, line in enumerate(handle, 1):
            if not line.strip():
                continue
            report.lines += 1
            where = f"{path}:{number}"
            try:
                row = json.loads(line)
                problem = _check_row(row, kind)
            except json.JSONDecodeError as exc:
                problem = f"malformed JSON ({exc.msg} at column {exc.colno})"
            if problem:
                message = f"{where}: {problem}"
                if strict:
                    raise DataError(message)
                log.warning("skipping sample %s", message)
                report.problems.append(message)
                continue
            samples.append(Sample(where, row))
    report.kept = len(samples)
    return samples, report


def load_frame(path: Path) -> np.ndarray:
    """A stored frame as (360, 640, 3) uint8 RGB; DataError names the file if it is
    missing, corrupt or of the wrong size."""
    try:
        with Image.open(path) as img:
            img.load()
            array = np.asarray(img.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError as exc:
        raise DataError(f"{path}: missing image file") from exc
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{path}: corrupt image file ({exc})") from exc
    if array.shape != (IMAGE_HEIGHT, IMAGE_WIDTH, 3):
        raise DataError(f"{path}: image is {array.shape}, expected {IMAGE_HEIGHT}x{IMAGE_WIDTH}x3")
    return array


def sample_window(
    root: Path, sample: Sample, frames: list[np.ndarray] | None = None, predicted: bool = False
) -> Window:
    """The ``interface.Window`` of a sample (what the tracker would have built live).

    predicted: build the history as the tracker's predicted-history protocol does (the
    previous decision's box and visibility repeated over the K-1 history slots), from the
    sample's ``prev_box`` / ``prev_visible``."""
    extra = sample.row["extra"]
    if frames is None:
        frames = [load_frame(Path(root) / p) for p in sample.row["images"]]
    boxes = np.asarray(extra["boxes"], np.float32)
    visible = np.asarray(extra["visible"], bool)
    if predicted and "prev_box" in extra:
        boxes = np.tile(np.asarray(extra["prev_box"], np.float32), (HISTORY_FRAMES - 1, 1))
        visible = np.full(HISTORY_FRAMES - 1, bool(extra.get("prev_visible")), bool)
    return Window(
        frames=np.stack(frames),
        prompt=extra.get("prompt") or extra.get("question", ""),
        poses=np.asarray(extra["poses"], np.float64),
        boxes=boxes,
        visible=visible,
        step=int(extra.get("end_frame", 0)) // HISTORY_FRAMES,
    )


class SampleDataset:
    """Samples of one kind ('track', 'cot' or 'cpt') read from JSONL files under ``root``.

    ``load(indices)`` returns the batch of the samples that loaded; the others are skipped,
    logged with file, line and image, and counted in ``skipped``."""

    def __init__(
        self, root: Path, files: list[Path], kind: str, config: CosFlyVLAConfig,
        strict: bool = False, sources: tuple[str, ...] | None = None, cache_frames: int = 256,
        predicted_history_p: float = 0.0, seed: int = 0,
    ) -> None:  # fmt: skip
        self.root, self.kind, self.config, self.strict = Path(root), kind, config, strict
        self.samples: list[Sample] = []
        self.reports: list[JsonlReport] = []
        for path in files:
            rows, report = read_jsonl(path, kind, strict)
            if sources is not None:
                rows = [s for s in rows if s.row["source"] in sources]
            self.samples += rows
            self.reports.append(report)
        if not self.samples:
            names = ", ".join(str(f) for f in files)
            raise DataError(f"{names}: no usable {kind} samples" +
                            (f" from sources {list(sources)}" if sources else ""))  # fmt: skip
        self.skipped: Counter = Counter()
        self.problems: list[str] = []
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._cache_size = cache_frames
        # A fixed, seeded subset of the samples is shown in the predicted-history form.
        draws = np.random.default_rng([seed, 17]).random(len(self.samples))
        self.predicted = draws < predicted_history_p

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def malformed_lines(self) -> int:
        return sum(len(r.problems) for r in self.reports)

    def buckets(self) -> list[str]:
        return [s.row["extra"].get("bucket", "cruise") for s in self.samples]

    def _frame(self, rel: str) -> np.ndarray:
        if rel in self._cache:
            self._cache.move_to_end(rel)
            return self._cache[rel]
        frame = load_frame(self.root / rel)
        self._cache[rel] = frame
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return frame

    def item(self, index: int) -> tuple[ModelInputs, Targets]:
        sample = self.samples[index]
        frames = [self._frame(p) for p in sample.row["images"]]
        window = sample_window(self.root, sample, frames, bool(self.predicted[index]))
        cfg = self.config
        inputs = process_window(window, cfg.processing, cfg.scales)
        extra = sample.row["extra"]
        if self.kind == "cpt":
            think = extra["answer"]
            chunk, box, visible = np.zeros((ACTION_HORIZON, 4)), np.zeros(4), False
        else:
            think = extra.get("think") if self.kind == "cot" else None
            chunk, box, visible = extra["chunk"], extra["box"], extra["visible_now"]
        targets = make_targets(np.asarray(chunk), np.asarray(box), visible, think=think)
        return inputs, targets

    def load(self, indices) -> tuple[ModelInputs, Targets, list[int]] | None:
        """Batch of the loadable samples among ``indices``: (inputs, targets, kept indices),
        or None if none loaded."""
        items, kept = [], []
        for index in indices:
            index = int(index)
            try:
                items.append(self.item(index))
                kept.append(index)
            except (DataError, ValueError) as exc:
                message = f"{self.samples[index].where}: {exc}"
                if self.strict:
                    raise DataError(message) from exc
                if len(self.problems) < 1000:
                    self.problems.append(message)
                self.skipped["bad_image" if isinstance(exc, DataError) else "bad_window"] += 1
                log.warning("skipping sample %s", message)
        if not items:
            return None
        return collate([i for i, _ in items]), collate_targets([t for _, t in items]), kept
