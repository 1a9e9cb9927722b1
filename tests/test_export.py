"""An exported MCAP equals the original minus its edits, and the original is never touched."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.catalog import edits as E
from server.catalog import sessions as S
from server.catalog.db import Catalog
from server.curate.edit_rules import Edit
from server.curate.session_export import ExportError, export_session
from server.curate.frames import PER_FRAME_TOPICS
from server.curate.library import Library
from server.synthetic.session import record_session
from server.settings import DataDir


def messages(path: Path) -> list[tuple[str, int, bytes, object]]:
    """(topic, log_time, raw CDR, decoded) of every message, read by mcap's own reader (summary and all)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None  # a complete, indexed file
        return [(c.topic, m.log_time, m.data, d) for _s, c, m, d in reader.iter_decoded_messages()]


@pytest.fixture
def lib(tmp_path: Path) -> Library:
    paths = DataDir(tmp_path / "data").ensure()
    cat = Catalog(paths.catalog)
    yield Library(paths, cat)
    cat.close()


def test_export_is_original_minus_edits(lib: Library) -> None:
    sid = record_session(lib.paths, lib.catalog, 60, labels=[0.0] * 60)
    for e in (Edit("trim", 4, 56), Edit("exclude", 10, 15), Edit("exclude", 30, 33), Edit("relabel", 20, 28, -0.2),
              Edit("relabel", 12, 14, 0.3)):  # the last relabel lies inside an exclude: no effect
        lib.add_edit(sid, e)
    row = lib.session(sid)
    src = lib.recording_path(row)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    idx, eff = lib.effective(row)
    out = export_session(src, idx, eff, E.active_edits(lib.catalog, sid), lib.paths.exports / "x.mcap", sid)
    assert hashlib.sha256(src.read_bytes()).hexdigest() == digest  # original untouched

    kept = [i for i in range(60) if 4 <= i < 56 and not 10 <= i < 15 and not 30 <= i < 33]
    relabeled = set(range(20, 28))
    assert out.frames == len(kept) == eff.kept
    orig, new = messages(src), messages(out.path)
    t = idx.capture_ns
    t_lo, t_hi = int(t[kept[0]]), int(t[kept[-1]])
    frame_of = {int(x): i for i, x in enumerate(t)}
    expected = []
    for topic, ns, raw, dec in orig:
        if topic in PER_FRAME_TOPICS:
            if frame_of[ns] not in kept:
                continue
        elif topic != "/tf_static" and not t_lo <= ns <= t_hi:  # the static transform always stays
            continue
        expected.append((topic, ns, raw, dec))
    assert [(a[0], a[1]) for a in new] == [(b[0], b[1]) for b in expected]
    changed = 0
    for (topic, ns, raw, dec), (_, _, raw0, dec0) in zip(new, expected):
        i = frame_of.get(ns)
        if topic in ("/steerlab/frame", "/cmd_vel/applied") and i in relabeled:
            changed += 1
            ang = dec.angular if topic == "/steerlab/frame" else dec.twist.angular.z
            assert ang == -0.2
            if topic == "/steerlab/frame":
                assert (dec.frame_seq, dec.capture_ns, dec.cmd_seq, dec.linear, dec.mode) == (
                    dec0.frame_seq, dec0.capture_ns, dec0.cmd_seq, dec0.linear, dec0.mode)
        else:
            assert raw == raw0  # every other message is copied byte for byte
    assert changed == 2 * len(relabeled)

    from server.curate.frames import build_index

    re_idx = build_index(out.path)
    assert np.array_equal(re_idx.seq, idx.seq[kept])
    assert np.allclose(re_idx.angular, [-0.2 if i in relabeled else 0.0 for i in kept])
    assert "steerlab.export" in re_idx.metadata and "steerlab.session" in re_idx.metadata
    assert "steerlab.summary" not in re_idx.metadata


def test_export_refuses_empty_and_source(lib: Library) -> None:
    sid = record_session(lib.paths, lib.catalog, 12)
    lib.add_edit(sid, Edit("exclude", 0, 12))
    row = lib.session(sid)
    idx, eff = lib.effective(row)
    with pytest.raises(ExportError, match="remove every frame"):
        export_session(lib.recording_path(row), idx, eff, [], lib.paths.exports / "e.mcap", sid)
    E.undo(lib.catalog, sid)
    idx, eff = lib.effective(row)
    with pytest.raises(ExportError, match="overwrite its source"):
        export_session(lib.recording_path(row), idx, eff, [], lib.recording_path(row), sid)
    assert S.get(lib.catalog, sid).frames == 12


def test_sessions_cli_edit_export_trash(lib: Library) -> None:
    import click
    from click.testing import CliRunner

    from server.cli.sessions_curate import COMMANDS

    group = click.Group("sessions", commands={c.name: c for c in COMMANDS})
    sid = record_session(lib.paths, lib.catalog, 30)

    def run(*a: str) -> Any:
        return CliRunner().invoke(group, [*a, "--data-dir", str(lib.paths.root)])

    r = run("edit", sid[:18], "exclude", "5", "10")
    assert r.exit_code == 0 and "removes 5" in r.output and "25 effective" in r.output
    r = run("edit", sid, "exclude", "8", "12")
    assert r.exit_code == 1 and "overlaps exclude" in r.output
    r = run("edit", sid, "trim", "0", "31")
    assert r.exit_code == 1 and "<= 30" in r.output
    assert "nothing to redo" in run("redo", sid).output
    assert "undid" in run("undo", sid).output and "redid" in run("redo", sid).output
    r = run("export", sid)
    assert r.exit_code == 0 and "25 of 30 frames" in r.output
    assert run("export", sid).exit_code == 1  # exists; --force overwrites
    assert run("export", sid, "--force").exit_code == 0
    assert run("delete", sid).exit_code == 0 and "already in the trash" in run("delete", sid).output
    assert run("restore", sid).exit_code == 0
    assert "no session" in run("delete", "zzz").output
