"""Edit arithmetic (property tests) and the catalog's undo/redo history."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.catalog import edits as E
from server.catalog import sessions as S
from server.catalog.db import Catalog
from server.curate import edit_rules as ed
from server.curate.labels import histogram, shift_effect, shift_labels

LEVELS = ed.LEVELS


@st.composite
def session_and_edits(draw: st.DrawFn) -> tuple[int, list[ed.Edit], np.ndarray]:
    """A recording length, labels, and a sequence of edits that check_new accepts, in order."""
    n = draw(st.integers(1, 60))
    labels = np.asarray(draw(st.lists(st.sampled_from(LEVELS), min_size=n, max_size=n)))
    edits: list[ed.Edit] = []
    for _ in range(draw(st.integers(0, 8))):
        kind = draw(st.sampled_from(ed.KINDS))
        a = draw(st.integers(0, n - 1))
        b = draw(st.integers(a + 1, n))
        e = ed.Edit(kind, a, b, draw(st.sampled_from(LEVELS)) if kind == "relabel" else None)
        try:
            edits.append(ed.check_new(n, edits, e))
        except ed.OverlappingEdit:
            pass
    return n, edits, labels


def brute_force(n: int, edits: list[ed.Edit], labels: np.ndarray) -> tuple[list[bool], list[float]]:
    """The same semantics, frame by frame, written as plainly as possible."""
    trims = [e for e in edits if e.kind == "trim"]
    keep = [True] * n
    if trims:
        t = trims[-1]
        keep = [t.start <= i < t.end for i in range(n)]
    for e in edits:
        if e.kind == "exclude":
            for i in range(e.start, e.end):
                keep[i] = False
    out = [float(x) for x in labels]
    for e in edits:
        if e.kind == "relabel":
            for i in range(e.start, e.end):
                out[i] = float(e.angular)
    return keep, out


@settings(max_examples=300, deadline=None)
@given(session_and_edits())
def test_apply_matches_brute_force_and_counts_add_up(case: tuple[int, list[ed.Edit], np.ndarray]) -> None:
    n, edits, labels = case
    eff = ed.apply(n, edits, labels)
    keep, out = brute_force(n, edits, labels)
    assert eff.keep.tolist() == keep
    assert np.allclose(eff.labels, out)
    # every removed frame is counted by exactly one edit
    assert sum(fx.removes for fx in eff.effects) == n - eff.kept
    # a relabel changes only kept frames, and exactly those whose label differs
    for fx in eff.effects:
        if fx.edit.kind == "relabel":
            rng = range(fx.edit.start, fx.edit.end)
            assert fx.frames == sum(keep[i] for i in rng)
            assert fx.changes == sum(keep[i] and abs(labels[i] - fx.edit.angular) > 1e-9 for i in rng)
        else:
            assert fx.changes == 0
    assert sum(fx.superseded for fx in eff.effects) == max(0, sum(e.kind == "trim" for e in edits) - 1)


@settings(max_examples=200, deadline=None)
@given(session_and_edits(), st.randoms(use_true_random=False))
def test_disjoint_excludes_commute(case: tuple[int, list[ed.Edit], np.ndarray], rnd) -> None:  # type: ignore[no-untyped-def]
    n, edits, _labels = case
    excl = [e for e in edits if e.kind == "exclude"]
    shuffled = excl[:]
    rnd.shuffle(shuffled)
    assert np.array_equal(ed.apply(n, excl).keep, ed.apply(n, shuffled).keep)


@settings(max_examples=200, deadline=None)
@given(session_and_edits())
def test_overlap_rules(case: tuple[int, list[ed.Edit], np.ndarray]) -> None:
    n, edits, _ = case
    for e in edits:
        if e.kind in ("exclude", "relabel"):
            clash = ed.Edit(e.kind, e.start, e.end, e.angular)
            with pytest.raises(ed.OverlappingEdit, match="overlaps"):
                ed.check_new(n, edits, clash)
    if n >= 1:  # a trim never clashes: the latest one wins
        ed.check_new(n, edits, ed.Edit("trim", 0, n))


@given(st.integers(1, 50), st.integers(-60, 60), st.integers(-60, 60))
def test_invalid_ranges_are_rejected_with_the_bounds(n: int, a: int, b: int) -> None:
    e = ed.Edit("exclude", a, b)
    if 0 <= a < b <= n:
        assert ed.check_new(n, [], e) == e
    else:
        with pytest.raises(ed.InvalidRange, match=f"0 <= start < end <= {n}"):
            ed.check_new(n, [], e)


def test_bad_kinds_and_levels() -> None:
    with pytest.raises(ed.InvalidEdit, match="unknown edit kind"):
        ed.check_new(10, [], ed.Edit("cut", 0, 3))
    with pytest.raises(ed.InvalidEdit, match="not a steering level"):
        ed.check_new(10, [], ed.Edit("relabel", 0, 3, 0.15))
    with pytest.raises(ed.InvalidEdit, match="needs an angular"):
        ed.check_new(10, [], ed.Edit("relabel", 0, 3))
    with pytest.raises(ed.InvalidEdit, match="takes no angular"):
        ed.check_new(10, [], ed.Edit("exclude", 0, 3, 0.1))
    assert ed.check_new(10, [], ed.Edit("relabel", 0, 3, 0.1000000001)).angular == 0.1
    assert ed.ranges_of(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from(LEVELS), min_size=2, max_size=40), st.integers(0, 500))
def test_latency_shift_uses_the_command_later(labels: list[float], shift_ms: int) -> None:
    t = np.arange(len(labels), dtype=np.int64) * 33_000_000 + 10**18
    s = shift_labels(t, np.asarray(labels), shift_ms)
    for i in range(len(labels)):
        target = t[i] + shift_ms * 1_000_000
        assert s.valid[i] == (target <= t[-1])
        j = max(k for k in range(len(labels)) if t[k] <= target)
        assert s.labels[i] == labels[j]
    eff = shift_effect(t, np.asarray(labels), np.ones(len(labels), bool), shift_ms)
    assert sum(eff["after"].values()) == eff["frames_after"] == len(labels) - eff["dropped"]
    assert eff["before"] == histogram(np.asarray(labels))
    with pytest.raises(ValueError, match="between 0 and"):
        shift_labels(t, np.asarray(labels), -5)


@pytest.fixture
def catalog_with_session(tmp_path: Path) -> tuple[Catalog, str]:
    cat = Catalog(tmp_path / "catalog.db")
    S.insert(cat, S.SessionRow(id="s1", robot_id="sim1", started_at=S.utc_now_iso(), path="recordings/s1.mcap",
                               status="complete", frames=100))  # fmt: skip
    yield cat, "s1"
    cat.close()


def test_catalog_undo_redo_is_linear_history(catalog_with_session: tuple[Catalog, str]) -> None:
    cat, sid = catalog_with_session
    a = E.add(cat, sid, ed.Edit("trim", 5, 95), 100)
    b = E.add(cat, sid, ed.Edit("exclude", 10, 20), 100)
    c = E.add(cat, sid, ed.Edit("relabel", 30, 40, -0.3), 100)
    assert [r.id for r in E.list_edits(cat, sid)] == [a.id, b.id, c.id]
    assert E.undo(cat, sid).id == c.id
    assert E.undo(cat, sid).id == b.id
    assert E.history(cat, sid) == {"can_undo": 1, "can_redo": 2}
    assert E.redo(cat, sid).id == b.id  # redo restores in the order they were made
    assert [e.kind for e in E.active_edits(cat, sid)] == ["trim", "exclude"]
    d = E.add(cat, sid, ed.Edit("exclude", 50, 60), 100)  # a new edit drops the redo history
    assert E.history(cat, sid) == {"can_undo": 3, "can_redo": 0}
    assert E.redo(cat, sid) is None
    assert [r.id for r in E.list_edits(cat, sid, include_undone=True)] == [a.id, b.id, d.id]
    for _ in range(3):
        assert E.undo(cat, sid) is not None
    assert E.undo(cat, sid) is None and E.active_edits(cat, sid) == []


def test_catalog_rejects_overlap_and_stores_nothing(catalog_with_session: tuple[Catalog, str]) -> None:
    cat, sid = catalog_with_session
    E.add(cat, sid, ed.Edit("exclude", 10, 20), 100)
    with pytest.raises(ed.OverlappingEdit):
        E.add(cat, sid, ed.Edit("exclude", 19, 30), 100)
    with pytest.raises(ed.InvalidRange):
        E.add(cat, sid, ed.Edit("exclude", 90, 101), 100)
    assert len(E.list_edits(cat, sid, include_undone=True)) == 1
    E.add(cat, sid, ed.Edit("exclude", 20, 30), 100)  # adjacent is fine: ranges are half-open
