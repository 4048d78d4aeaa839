"""The deterministic, seeded train / validation / test split over distinct events.

A split is saved as JSON of event content hashes (``runtime.data.events.event_hash``),
so training, evaluation and the runtime all use the same events whatever order the
files were read in. The split of the shared NGSIM events (seed 0) ships as package data.

The sorted distinct hashes are shuffled once with the seed; the first 60 % train, the
next 15 % validate (model selection) and the last 25 % test (scored once, at the end).
Because the test events are the tail of the same shuffle that made the project's first
70/30 split, the shipped test split (139 events) is a subset of that first test split
(167 events): the classical baselines, tuned on the first 390 training events, have
never seen a test event either.

A split file without a ``validation`` list (a 70/30 file of the first version) still
loads, with no validation events.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.common.atomic import write_json_atomic
from runtime.data.events import EventDataError, EventSet

TRAIN_FRACTION = 0.6
"""Share of the distinct events the models are trained on."""
VALIDATION_FRACTION = 0.15
"""Share on which the model is chosen. The paper splits 70/30 train/test and chooses on
test (section "Training the DDPG Velocity Control Model"); this project keeps test for the
final score alone."""
PARTS = ("train", "validation", "test")
_HEX64 = re.compile(r"[0-9a-f]{64}")
DEFAULT_SPLIT_FILE = Path(__file__).resolve().parents[1] / "assets" / "ngsim_split.json"


@dataclass(frozen=True)
class Split:
    train: tuple[str, ...]
    test: tuple[str, ...]
    seed: int
    train_fraction: float
    validation: tuple[str, ...] = ()
    validation_fraction: float = 0.0

    @property
    def sha256(self) -> str:
        """Identity of the split: sha256 over the sorted hashes of each part (a split without
        validation events keeps the identity of the 70/30 format)."""
        parts = [("train", self.train)] + ([("validation", self.validation)] if self.validation else [])
        text = ";".join(f"{name}:" + ",".join(sorted(hashes)) for name, hashes in parts + [("test", self.test)])
        return hashlib.sha256(text.encode()).hexdigest()

    def part(self, events: EventSet, name: str) -> EventSet:
        """The events of one part ("train", "validation" or "test"); every event must belong
        to the split."""
        if name not in PARTS:
            raise ValueError(f"unknown split part {name!r}; choose from {', '.join(PARTS)}")
        known = set(self.train) | set(self.validation) | set(self.test)
        unknown = [e for e in events if e.hash not in known]
        if unknown:
            raise EventDataError(
                f"{len(unknown)} event(s) are not in this split (first: {unknown[0].source} event "
                f"{unknown[0].index}); make a split for these events with `cf-data split`"
            )
        return events.select(getattr(self, name))

    def apply(self, events: EventSet) -> tuple[EventSet, EventSet]:
        """(train, test) subsets; the validation events are in neither."""
        return self.part(events, "train"), self.part(events, "test")

    def restricted_to(self, events: EventSet) -> Split:
        """The same split listing only the hashes of ``events`` (a run's record of exactly
        the events it used)."""
        have = set(events.hashes)
        keep = {name: tuple(h for h in getattr(self, name) if h in have) for name in PARTS}
        return Split(keep["train"], keep["test"], self.seed, self.train_fraction, keep["validation"],
                     self.validation_fraction)

    def save(self, path: str | Path) -> Path:
        body = {
            "seed": self.seed,
            "train_fraction": self.train_fraction,
            "validation_fraction": self.validation_fraction,
            "split_sha256": self.sha256,
            "train": list(self.train),
            "validation": list(self.validation),
            "test": list(self.test),
        }
        return write_json_atomic(path, body, indent=1)


def make_split(hashes: Sequence[str], seed: int = 0, train_fraction: float = TRAIN_FRACTION,
               validation_fraction: float = VALIDATION_FRACTION) -> Split:
    """Shuffle the sorted distinct hashes with ``seed``: the first ``train_fraction`` train,
    the next ``validation_fraction`` validate, the rest test (at least one train and one test
    event; validation may be empty for tiny sets)."""
    if not 0.0 < train_fraction < 1.0 or not 0.0 <= validation_fraction < 1.0 - train_fraction:
        raise ValueError(f"split fractions train {train_fraction}, validation {validation_fraction}: need "
                         "0 < train, 0 <= validation and train + validation < 1")
    distinct = sorted(set(hashes))
    if len(distinct) < 2:
        raise EventDataError("a train/test split needs at least 2 distinct events")
    n = len(distinct)
    order = np.random.default_rng(seed).permutation(n)
    n_train = min(max(int(round(train_fraction * n)), 1), n - 1)
    n_val = min(int(round(validation_fraction * n)), n - 1 - n_train)
    shuffled = [distinct[i] for i in order]
    return Split(tuple(shuffled[:n_train]), tuple(shuffled[n_train + n_val:]), seed, train_fraction,
                 tuple(shuffled[n_train:n_train + n_val]), validation_fraction)


def load_split(path: str | Path = DEFAULT_SPLIT_FILE) -> Split:
    """Read a split saved by :meth:`Split.save`; an edited or damaged file is refused."""
    path = Path(path)
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
        split = Split(tuple(body["train"]), tuple(body["test"]), int(body["seed"]), float(body["train_fraction"]),
                      tuple(body.get("validation", ())), float(body.get("validation_fraction", 0.0)))
        recorded = body["split_sha256"]
    # RecursionError: JSON nested thousands deep ([[[[...), which json.loads cannot parse
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
        raise EventDataError(f"{path}: not a split file ({type(exc).__name__}: {exc})") from None
    listed = split.train + split.validation + split.test
    bad = [h for h in listed if not (isinstance(h, str) and _HEX64.fullmatch(h))]
    if bad:
        raise EventDataError(f"{path}: {len(bad)} entry(ies) are not event hashes (first: {bad[0]!r})")
    for name in PARTS:
        hashes = getattr(split, name)
        if len(set(hashes)) != len(hashes):
            raise EventDataError(f"{path}: an event hash is listed twice in {name}")
    for a, b in (("train", "test"), ("train", "validation"), ("validation", "test")):
        both = set(getattr(split, a)) & set(getattr(split, b))
        if both:
            raise EventDataError(f"{path}: {len(both)} event(s) are in both {a} and {b}")
    if recorded != split.sha256:
        raise EventDataError(f"{path}: split_sha256 does not match its hashes (edited by hand?)")
    return split


def split_for(events: EventSet, split_file: str | Path | None = None, seed: int = 0) -> Split:
    """The saved split if it covers these events, else a new seeded one over them."""
    path = Path(split_file) if split_file else DEFAULT_SPLIT_FILE
    if path.is_file():
        split = load_split(path)
        known = set(split.train) | set(split.validation) | set(split.test)
        if all(h in known for h in events.hashes):
            return split
        if split_file:
            raise EventDataError(f"{path}: does not cover all events; make one with `cf-data split`")
    return make_split(events.hashes, seed)
