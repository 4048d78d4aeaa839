"""The seeded 60/15/25 train/validation/test split over distinct events, saved as content hashes."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from runtime.data.events import Event, EventDataError, EventSet
from runtime.data.split import DEFAULT_SPLIT_FILE, Split, load_split, make_split, split_for


def fake_hashes(n: int, salt: str = "") -> list[str]:
    return [hashlib.sha256(f"{salt}{i}".encode()).hexdigest() for i in range(n)]


def test_deterministic_for_a_seed_and_order_free():
    h = fake_hashes(100)
    a = make_split(h, seed=3)
    assert a == make_split(h, seed=3)
    assert a == make_split(list(reversed(h)) + h[:10], seed=3)  # order and repeats do not matter
    assert a != make_split(h, seed=4)


@pytest.mark.parametrize("n", [2, 3, 10, 100, 557])
def test_60_15_25_disjoint_and_complete(n):
    s = make_split(fake_hashes(n), seed=0)
    parts = [set(s.train), set(s.validation), set(s.test)]
    assert sum(map(len, parts)) == n and set().union(*parts) == set(fake_hashes(n))
    assert not parts[0] & parts[1] and not parts[0] & parts[2] and not parts[1] & parts[2]
    n_train = min(max(round(0.6 * n), 1), n - 1)
    assert len(s.train) == n_train and len(s.validation) == min(round(0.15 * n), n - 1 - n_train)
    assert len(s.test) >= 1
    assert s.seed == 0 and (s.train_fraction, s.validation_fraction) == (0.6, 0.15)


def test_test_events_are_the_tail_of_the_70_30_shuffle():
    """The same seed's 70/30 split holds every test event of the 60/15/25 one (the baselines
    tuned on the 70 % never saw a test event)."""
    h = fake_hashes(557)
    old, new = make_split(h, seed=0, train_fraction=0.7, validation_fraction=0.0), make_split(h, seed=0)
    assert not old.validation and set(new.test) < set(old.test)
    assert set(new.train) < set(old.train)


def test_bad_fractions_are_refused():
    for train, val in ((0.0, 0.1), (1.0, 0.0), (0.6, 0.4), (0.5, -0.1)):
        with pytest.raises(ValueError, match="fractions"):
            make_split(fake_hashes(10), train_fraction=train, validation_fraction=val)


def test_needs_two_events():
    with pytest.raises(EventDataError, match="at least 2"):
        make_split(fake_hashes(1))


def test_save_and_load_by_hash(tmp_path):
    s = make_split(fake_hashes(50), seed=11)
    path = s.save(tmp_path / "sub" / "split.json")
    assert not list(path.parent.glob(".*.tmp"))
    body = json.loads(path.read_text())
    assert body["split_sha256"] == s.sha256 and body["seed"] == 11
    assert load_split(path) == s


def _tamper(path, edit):
    body = json.loads(path.read_text())
    edit(body)
    path.write_text(json.dumps(body))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda b: b["train"].append(b["test"].pop()), "split_sha256 does not match"),
        (lambda b: b["test"].append(b["train"][0]), "in both train and test"),
        (lambda b: b["validation"].append(b["test"][0]), "in both validation and test"),
        (lambda b: b["train"].append(b["train"][0]), "listed twice"),
        (lambda b: b["train"].__setitem__(0, "not-a-hash"), "not event hashes"),
        (lambda b: b.pop("split_sha256"), "not a split file"),
        (lambda b: b.pop("seed"), "not a split file"),
    ],
)
def test_tampered_file_is_rejected(tmp_path, edit, message):
    path = make_split(fake_hashes(30), seed=1).save(tmp_path / "split.json")
    _tamper(path, edit)
    with pytest.raises(EventDataError, match=rf"split\.json: .*{message}"):
        load_split(path)


def test_a_70_30_file_of_the_first_version_still_loads(tmp_path):
    """No validation list: it loads with no validation events and keeps its identity."""
    s = make_split(fake_hashes(40), seed=5, train_fraction=0.7, validation_fraction=0.0)
    body = {"seed": 5, "train_fraction": 0.7, "train": list(s.train), "test": list(s.test)}
    text = "train:" + ",".join(sorted(s.train)) + ";test:" + ",".join(sorted(s.test))
    body["split_sha256"] = hashlib.sha256(text.encode()).hexdigest()
    (tmp_path / "old.json").write_text(json.dumps(body))
    loaded = load_split(tmp_path / "old.json")
    assert loaded.validation == () and loaded.sha256 == s.sha256 and loaded.train == s.train


def test_unreadable_file_is_rejected(tmp_path):
    path = tmp_path / "split.json"
    path.write_text("{not json")
    with pytest.raises(EventDataError, match=r"split\.json: not a split file"):
        load_split(path)


def _event_set(n: int) -> EventSet:
    rng = np.random.default_rng(0)
    events = []
    for i in range(n):
        v = rng.uniform(5, 20, 20)
        events.append(Event(np.column_stack([np.full(20, 30.0), v, np.zeros(20), v]), "mem", i))
    return EventSet(events)


def test_parts_apply_and_split_for(tmp_path):
    es = _event_set(20)
    s = make_split(es.hashes, seed=2)
    train, test = s.apply(es)
    val = s.part(es, "validation")
    assert (len(train), len(val), len(test)) == (12, 3, 5)
    assert set(train.hashes) == set(s.train) and set(test.hashes) == set(s.test)
    assert set(val.hashes) == set(s.validation)
    with pytest.raises(ValueError, match="unknown split part"):
        s.part(es, "dev")
    path = s.save(tmp_path / "split.json")
    assert split_for(es, path) == s
    other = _event_set(25)  # 5 events this split does not know
    with pytest.raises(EventDataError, match="not in this split"):
        s.apply(other)
    with pytest.raises(EventDataError, match="does not cover all events"):
        split_for(other, path)
    few = EventSet(list(es)[:8])
    sub = s.restricted_to(few)
    assert set(sub.train + sub.validation + sub.test) == set(few.hashes)
    assert set(sub.validation) <= set(s.validation) and sub.seed == s.seed


@pytest.mark.ngsim
def test_shipped_split_is_make_split_of_the_shared_events_seed_0(ngsim_events):
    shipped = load_split(DEFAULT_SPLIT_FILE)
    assert shipped == make_split(ngsim_events.hashes, seed=0)
    assert (len(shipped.train), len(shipped.validation), len(shipped.test)) == (334, 84, 139)
    assert split_for(ngsim_events) == shipped
    parts = [shipped.part(ngsim_events, name) for name in ("train", "validation", "test")]
    assert sum(map(len, parts)) == 557
    assert isinstance(shipped, Split)
