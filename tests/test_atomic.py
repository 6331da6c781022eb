"""russ_sim.atomic: a write either replaces the file whole or leaves the old one untouched."""

import json
import stat

import numpy as np
import pytest

from russ_sim.atomic import atomic_path, write_json, write_text


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "summary.json"
    write_text(target, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_a_finished_write_replaces_the_file_readable_by_all(tmp_path):
    target = tmp_path / "out" / "r.json"  # the folder is made
    write_json(target, {"x": np.float32(1.5), "n": np.int64(3), "bad": np.float64("nan"), "a": np.arange(2)})
    assert json.loads(target.read_text()) == {"x": 1.5, "n": 3, "bad": None, "a": [0, 1]}
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json(tmp_path / "o.json", {"o": object()})
    assert not (tmp_path / "o.json").exists() and not list(tmp_path.glob("o.json.*"))
