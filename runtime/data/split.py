"""The deterministic, seeded 70/30 train/test split over distinct events.

A split is saved as JSON of event content hashes (``runtime.data.events.event_hash``),
so training, evaluation and the runtime all use the same events whatever order the
files were read in. The split of the shared NGSIM events (seed 0) ships as package data.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.atomic import write_json_atomic
from runtime.data.events import EventDataError, EventSet

TRAIN_FRACTION = 0.7
"""Paper, section "Training the DDPG Velocity Control Model": 70 % train, 30 % test."""
_HEX64 = re.compile(r"[0-9a-f]{64}")
DEFAULT_SPLIT_FILE = Path(__file__).resolve().parents[1] / "assets" / "ngsim_split.json"


@dataclass(frozen=True)
class Split:
    train: tuple[str, ...]
    test: tuple[str, ...]
    seed: int
    train_fraction: float

    @property
    def sha256(self) -> str:
        """Identity of the split: sha256 over the sorted train then test hashes."""
        text = "train:" + ",".join(sorted(self.train)) + ";test:" + ",".join(sorted(self.test))
        return hashlib.sha256(text.encode()).hexdigest()

    def apply(self, events: EventSet) -> tuple[EventSet, EventSet]:
        """(train, test) subsets; every event must belong to the split."""
        known = set(self.train) | set(self.test)
        unknown = [e for e in events if e.hash not in known]
        if unknown:
            raise EventDataError(
                f"{len(unknown)} event(s) are not in this split (first: {unknown[0].source} event "
                f"{unknown[0].index}); make a split for these events with `cf-data split`"
            )
        return events.select(self.train), events.select(self.test)

    def save(self, path: str | Path) -> Path:
        body = {
            "seed": self.seed,
            "train_fraction": self.train_fraction,
            "split_sha256": self.sha256,
            "train": list(self.train),
            "test": list(self.test),
        }
        return write_json_atomic(path, body, indent=1)


def make_split(hashes: Sequence[str], seed: int = 0, train_fraction: float = TRAIN_FRACTION) -> Split:
    """Shuffle the sorted distinct hashes with ``seed``; the first 70 % train."""
    distinct = sorted(set(hashes))
    if len(distinct) < 2:
        raise EventDataError("a train/test split needs at least 2 distinct events")
    order = np.random.default_rng(seed).permutation(len(distinct))
    n_train = min(max(int(round(train_fraction * len(distinct))), 1), len(distinct) - 1)
    shuffled = [distinct[i] for i in order]
    return Split(tuple(shuffled[:n_train]), tuple(shuffled[n_train:]), seed, train_fraction)


def load_split(path: str | Path = DEFAULT_SPLIT_FILE) -> Split:
    """Read a split saved by :meth:`Split.save`; an edited or damaged file is refused."""
    path = Path(path)
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
        split = Split(tuple(body["train"]), tuple(body["test"]), int(body["seed"]), float(body["train_fraction"]))
        recorded = body["split_sha256"]
    # RecursionError: JSON nested thousands deep ([[[[...), which json.loads cannot parse
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
        raise EventDataError(f"{path}: not a split file ({type(exc).__name__}: {exc})") from None
    bad = [h for h in split.train + split.test if not (isinstance(h, str) and _HEX64.fullmatch(h))]
    if bad:
        raise EventDataError(f"{path}: {len(bad)} entry(ies) are not event hashes (first: {bad[0]!r})")
    if len(set(split.train)) != len(split.train) or len(set(split.test)) != len(split.test):
        raise EventDataError(f"{path}: an event hash is listed twice")
    if set(split.train) & set(split.test):
        raise EventDataError(f"{path}: {len(set(split.train) & set(split.test))} event(s) are in both train and test")
    if recorded != split.sha256:
        raise EventDataError(f"{path}: split_sha256 does not match its hashes (edited by hand?)")
    return split


def split_for(events: EventSet, split_file: str | Path | None = None, seed: int = 0) -> Split:
    """The saved split if it covers these events, else a new seeded one over them."""
    path = Path(split_file) if split_file else DEFAULT_SPLIT_FILE
    if path.is_file():
        split = load_split(path)
        known = set(split.train) | set(split.test)
        if all(h in known for h in events.hashes):
            return split
        if split_file:
            raise EventDataError(f"{path}: does not cover all events; make one with `cf-data split`")
    return make_split(events.hashes, seed)
