"""po4ao.common.rerun_log: targets, column buffers, saved recordings read back, merging."""

from __future__ import annotations

import numpy as np
import pytest

from po4ao.common.rerun_log import (
    ColumnBuffer,
    Fleet,
    Recorder,
    RerunTarget,
    entity_rows,
    merge,
    parse_target,
)


@pytest.mark.parametrize("values, error", [
    (["loud"], "unknown mode"), (["save"], "takes one PATH"), (["connect"], "takes one URL"),
    (["spawn", "x"], "takes no argument"), (["save", "a.rrd", "b.rrd"], "takes one PATH"),
])
def test_bad_targets_are_refused_with_the_reason(values, error):
    with pytest.raises(ValueError, match=error):
        parse_target(values, "rid")


def test_target_round_trips_through_its_argv():
    t = parse_target(["connect", "rerun+http://127.0.0.1:9876/proxy"], "loop-1", "/po4ao/")
    assert t == RerunTarget("connect", "rerun+http://127.0.0.1:9876/proxy", "loop-1", "po4ao")
    argv = t.argv()
    assert argv == ["--rerun", "connect", "rerun+http://127.0.0.1:9876/proxy", "--rerun-id", "loop-1", "--rerun-root", "po4ao"]
    assert RerunTarget().argv() == [] and not Recorder("plant", None).enabled


def test_column_buffer_keeps_rows_in_order_and_empties_on_take():
    b = ColumnBuffer(("a", "b"), 3)
    for i in range(3):
        b.add(10 + i, 1000 + i, float(i), 2.0 * i)
    assert b.full
    frames, wall, values = b.take()
    assert frames.tolist() == [10, 11, 12] and wall.tolist() == [1000, 1001, 1002]
    np.testing.assert_array_equal(values, [[0, 0], [1, 2], [2, 4]])
    assert b.n == 0 and not b.full and len(b.take()[0]) == 0


def test_saved_recordings_read_back_and_merge_into_one(tmp_path):
    a, b = tmp_path / "plant.rrd", tmp_path / "actor.rrd"
    with Recorder("plant", RerunTarget("save", str(a), "rid-7", "po4ao")) as rec:
        buf = ColumnBuffer(("residual_nm",), 250)
        for i in range(600):
            buf.add(i, 1_700_000_000_000_000_000 + i, 50.0)
            if buf.full:
                rec.send(buf)
        rec.send(buf)
        rec.image("wfs", 3, 0, np.zeros((8, 8)))
    with Recorder("actor", RerunTarget("save", str(b), "rid-7", "po4ao")) as rec:
        rec.columns(np.arange(5), np.arange(5), ["latency_us"], np.ones((5, 1)))
    assert entity_rows(a) == {"/po4ao/plant/residual_nm": 600, "/po4ao/plant/wfs": 1}
    merged = tmp_path / "all.rrd"
    merge([a, b], merged, "rid-7")
    from rerun.chunk import RrdReader

    assert [r.recording_id for r in RrdReader(str(merged)).recordings()] == ["rid-7"]
    assert entity_rows(merged) == {"/po4ao/plant/residual_nm": 600, "/po4ao/plant/wfs": 1, "/po4ao/actor/latency_us": 5}


def test_fleet_in_save_mode_gives_each_service_its_own_part(tmp_path):
    fleet = Fleet(RerunTarget("save", str(tmp_path / "run" / "recording.rrd"), "loop-x"))
    argv = fleet.argv("actor", "po4ao")
    assert argv[:2] == ["--rerun", "save"] and argv[2].endswith("run/rerun/actor-po4ao.rrd")
    assert argv[3:] == ["--rerun-id", "loop-x", "--rerun-root", "po4ao"]
    assert fleet.finish() is None  # nothing was saved: nothing to merge
    assert Fleet(RerunTarget()).argv("plant", "x") == []
