"""Task settings: one validation layer for the YAML task file, `russ-sim run --set` and
gym.make / load_task kwargs; checkpoints with non-finite weights refused; `--out` checked
before any work. Nothing here builds a model or runs an episode."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import russ_sim.envs  # noqa: F401  (registers the ids)
from russ_sim import config as cfg
from russ_sim.atomic import usable_dir
from russ_sim.cli import main
from russ_sim.config import (
    FIELD_NAMES,
    FIELD_TYPES,
    RULES,
    SAFETY_FORCE_LIMIT_N,
    ConfigError,
    TaskConfig,
    available_tasks,
    load_task,
    parse_setting,
    replace,
)
from russ_sim.perception.checkpoint import CheckpointError, read_checkpoint, save_checkpoint


class Reached(Exception):
    """Raised by a stand-in for the first expensive step: the checks let the input through."""


@pytest.fixture
def no_work(monkeypatch):
    """Stand-ins for the episode, the sweep and the model build that record their input and
    stop; a bad setting must be refused before any of them is called."""
    import russ_sim.episode as episode
    import russ_sim.envs.scan_env as scan_env
    import russ_sim.experiments as experiments

    seen = {}

    def run_episode(**kw):
        seen["run"] = kw
        raise Reached("run_episode")

    def run_sweep(*a, **kw):
        seen["sweep"] = a
        raise Reached("run_sweep")

    def build_model(*a, **kw):
        raise Reached("build_model")

    monkeypatch.setattr(episode, "run_episode", run_episode)
    monkeypatch.setattr(experiments, "run_sweep", run_sweep)
    monkeypatch.setattr(scan_env, "build_model", build_model)
    return seen


# Issue 20's bad settings: (field, as YAML text, as a Python value).
BAD = [
    ("observe_rgb", "'false'", "false"),
    ("scan_force_n", "abc", "abc"),
    ("scan_speed_m_s", "1e9", 1e9),
    ("camera_width", "-512", -512),
    ("episode_s", "inf", math.inf),
    ("target_force_n", "-5", -5),
    ("max_correction_deg", "-10", -10),
    ("initial_jitter_m", "-0.5", -0.5),
    ("safety_force_n", "1000", 1000),
]


def _task_file(tmp_path: Path, body: str, stem: str = "my_task") -> Path:
    path = tmp_path / f"{stem}.yaml"
    path.write_text(body)
    return path


@pytest.mark.parametrize("key,text,value", BAD, ids=[b[0] for b in BAD])
def test_bad_setting_is_refused_by_every_route(tmp_path, no_work, key, text, value):
    path = _task_file(tmp_path, f"name: my_task\nmoves: 0\n{key}: {text}\n")
    with pytest.raises(ConfigError, match=key) as exc:
        load_task(path)
    assert str(path) in str(exc.value) and "is not valid: must be" in str(exc.value)

    with pytest.raises(SystemExit) as stop:
        main(["run", "--set", f"{key}={text}", "--out", str(tmp_path / "out"), "--quiet", "--no-record"])
    message = str(stop.value.code)
    assert message.startswith("russ-sim run: ") and f"{key}=" in message and "must be" in message
    assert "run" not in no_work

    with pytest.raises(ConfigError, match=f"^{key}=.* is not valid: must be"):
        load_task("static_scan", **{key: value})
    with pytest.raises(ValueError, match=f"^{key}=.* is not valid: must be"):
        gym.make("russ_sim/StaticScan-v0", **{key: value})


def test_good_settings_pass_every_route_with_their_types(tmp_path, no_work):
    """The routes accept what is valid (the stand-ins are reached) and give the annotated types."""
    with pytest.raises(Reached, match="run_episode"):
        main(["run", "--set", "scan_speed_m_s=1e-2", "--set", "observe_rgb=false", "--set", "moves=2",
              "--set", "move_window_s=[5, 2e1]", "--out", str(tmp_path / "out"), "--quiet", "--no-record"])
    c = no_work["run"]["config"]
    assert c.scan_speed_m_s == 0.01 and c.observe_rgb is False and c.moves == 2 and type(c.moves) is int
    assert c.move_window_s == (5.0, 20.0) and all(type(x) is float for x in c.move_window_s)

    c = load_task(_task_file(tmp_path, "name: my_task\nscan_speed_m_s: 1e-2\nepisode_s: 60\nmoves: 3.0\n"))
    assert (c.name, c.scan_speed_m_s, c.episode_s, c.moves) == ("my_task", 0.01, 60.0, 3)
    assert type(c.episode_s) is float and type(c.moves) is int

    c = load_task("static_scan", observe_rgb=np.bool_(False), moves=np.int64(2), episode_s=np.float32(10.0))
    assert c.observe_rgb is False and c.moves == 2 and c.episode_s == 10.0
    with pytest.raises(Reached, match="build_model"):
        gym.make("russ_sim/StaticScan-v0", observe_rgb=False, scan_speed_m_s=0.1)


def test_the_type_layer_takes_only_the_annotated_type():
    for key, value in [("observe_rgb", 1), ("observe_rgb", "true"), ("observe_rgb", None),  # bool: only a bool
                       ("moves", True), ("moves", 2.5), ("moves", "3"),  # int: no bool, no fraction, no str
                       ("episode_s", True), ("episode_s", "60"), ("episode_s", math.nan),  # float: a finite number
                       ("action_mode", 1), ("move_window_s", (1.0,)), ("move_window_s", ("a", 2.0)),
                       ("move_window_s", 5.0), ("reward_weights", [1.0])]:
        with pytest.raises(ConfigError, match=rf"^{key}(\[\d\])?=.* is not valid: must be") as exc:
            TaskConfig(**{key: value})
        assert exc.value.field == key
    assert TaskConfig(moves=2.0).moves == 2 and TaskConfig(episode_s=60).episode_s == 60.0


def test_every_field_has_a_type_and_a_range_check():
    """A new TaskConfig field without an entry in RULES, or with an annotation the type layer
    does not handle, fails here."""
    assert set(RULES) == set(FIELD_NAMES), f"fields without a rule: {sorted(set(FIELD_NAMES) - set(RULES))}"
    default = TaskConfig()
    for f in dataclasses.fields(TaskConfig):
        assert cfg._typed(f.name, FIELD_TYPES[f.name], getattr(default, f.name)) == getattr(default, f.name)
        assert RULES[f.name].ok(getattr(default, f.name), default), f.name


def test_ranges_and_the_sourced_force_limits():
    assert SAFETY_FORCE_LIMIT_N == 34.5  # Sensors 25(11):3415, 2025
    assert TaskConfig(safety_force_n=34.5).safety_force_n == 34.5
    with pytest.raises(ConfigError, match=r"safety_force_n=34.6 is not valid: must be in \(0, 34.5\] N"):
        TaskConfig(safety_force_n=34.6)
    with pytest.raises(ConfigError, match=r"max_force_n=20.0 is not valid: must be in \(0, safety_force_n=10\]"):
        TaskConfig(safety_force_n=10.0)
    assert TaskConfig(max_force_n=25.0).max_force_n == 25.0  # equal to the safety limit
    with pytest.raises(ConfigError, match=r"scan_force_n=6.0 .* must be in \[0, max_force_n=5\]"):
        TaskConfig(max_force_n=5.0, delta_force_n=0.5, scan_force_n=6.0)
    assert TaskConfig(scan_speed_m_s=0.1).scan_speed_m_s == 0.1
    for key, value in [("scan_speed_m_s", 0.1001), ("scan_speed_m_s", 0.0), ("camera_height", 400),
                       ("camera_width", 4096), ("still_width", 1534), ("control_hz", 50.0), ("camera_fps", 200.0),
                       ("move_duration_s", (0.0, 1.0)), ("move_window_s", (30.0, 14.0)),
                       ("move_translation_m", (-0.1, 0.1)), ("dice_threshold", 1.0), ("n_update", 0),
                       ("sensor_latency_frames", 2), ("move_case", 3), ("mask_backend", "magic"), ("name", ""),
                       ("name", "a/b"), ("reward_weights", {"force": -1.0}), ("reward_weights", {"speed": 1.0}),
                       ("plan_tilt_error_deg", 91.0), ("initial_jitter_deg", -1.0), ("delta_force_n", 30.0)]:
        with pytest.raises(ConfigError, match=rf"^{key}=.* is not valid: must be"):
            TaskConfig(**{key: value})
    # The rectangle's sides are not a (low, high) interval.
    assert TaskConfig(move_translation_m=(0.14, 0.11)).move_translation_m == (0.14, 0.11)
    assert TaskConfig(camera_width=640, camera_height=480).camera_height == 480
    assert TaskConfig(mask_backend="oracle").ground_truth_masks is True
    with pytest.raises(ConfigError, match="sensor_latency_frames=1"):
        TaskConfig(sensor_process=True)
    with pytest.raises(ConfigError, match="episode_s=-1.0"):
        replace(TaskConfig(), episode_s=-1.0)
    with pytest.raises(ConfigError, match="valid keys: name, moves"):
        replace(TaskConfig(), speed=1.0)


def test_shipped_tasks_load_under_their_names():
    assert {"motion_aware_scan", "static_scan", "fast_scan"} <= set(available_tasks())
    for task in available_tasks():
        assert load_task(task).name == task
        assert load_task(cfg.tasks_dir() / f"{task}.yaml") == load_task(task)


def test_task_files_are_read_strictly(tmp_path):
    path = _task_file(tmp_path, "name: my_task\nmoves: 1\ncamera_fps: 30: 1\n")
    with pytest.raises(ConfigError, match=rf"{path}: YAML syntax error at line 3, column \d+: mapping values"):
        load_task(path)
    path = _task_file(tmp_path, "name: my_task\nmove_window_s: [1, 2\nmoves: 1\n")
    with pytest.raises(ConfigError, match=rf"{path}: YAML syntax error at line 3"):
        load_task(str(path))
    for body in ("", "# a comment only\n", "{}\n"):
        with pytest.raises(ConfigError, match=rf"task file {path} is empty"):
            load_task(_task_file(tmp_path, body))
    with pytest.raises(ConfigError, match="must hold a mapping of TaskConfig fields.*got a list"):
        load_task(_task_file(tmp_path, "- moves: 1\n"))
    with pytest.raises(ConfigError, match=r"unknown config keys \['3', 'speed'\] in .*my_task.yaml; valid keys: name"):
        load_task(_task_file(tmp_path, "name: my_task\nspeed: 1\n3: 4\n"))
    with pytest.raises(ConfigError, match="says name: 'other', but its file stem is 'my_task'"):
        load_task(_task_file(tmp_path, "name: other\nmoves: 0\n"))
    assert load_task(_task_file(tmp_path, "moves: 0\n")).name == "my_task"  # no name: the stem
    with pytest.raises(ConfigError, match="task file .*nowhere.yaml does not exist"):
        load_task(tmp_path / "nowhere.yaml")
    with pytest.raises(ConfigError, match=r"unknown task 'nowhere'; available: \[.*'static_scan'"):
        load_task("nowhere")
    # A bad override is named as such, a bad file value with the file.
    path = _task_file(tmp_path, "name: my_task\nepisode_s: 0\n")
    with pytest.raises(ConfigError, match=rf"^{path}: episode_s=0.0 is not valid"):
        load_task(path)
    with pytest.raises(ConfigError, match=r"^episode_s=-2.0 is not valid"):
        load_task(path, episode_s=-2.0)


def test_set_values_are_parsed_and_checked():
    assert parse_setting("scan_speed_m_s=1e-2") == ("scan_speed_m_s", 0.01)
    assert parse_setting("observe_rgb=false") == ("observe_rgb", False)
    assert parse_setting("move_window_s=[1, 2e1]") == ("move_window_s", [1.0, 20.0])
    assert parse_setting("observe_rgb='false'") == ("observe_rgb", "false")  # refused later, by the type
    with pytest.raises(ConfigError, match="valid keys: name, moves"):
        parse_setting("speed=1")
    with pytest.raises(ConfigError, match="a setting is KEY=VALUE, got 'moves'"):
        parse_setting("moves")
    with pytest.raises(ConfigError, match=r"moves: '\[1' is not a YAML value"):
        parse_setting("moves=[1")


def test_run_refuses_a_bad_set_or_task_with_a_message(tmp_path, no_work):
    for argv, expected in [(["--set", "speed=1"], "unknown config keys ['speed']; valid keys: name"),
                           (["--set", "moves"], "a setting is KEY=VALUE"),
                           (["--task", "nowhere"], "unknown task 'nowhere'"),
                           (["--task", str(_task_file(tmp_path, ""))], "is empty")]:
        with pytest.raises(SystemExit) as stop:
            main(["run", *argv, "--out", str(tmp_path / "out"), "--quiet", "--no-record"])
        assert str(stop.value.code).startswith("russ-sim run: ") and expected in str(stop.value.code)
    assert "run" not in no_work


def test_checkpoint_with_non_finite_weights_is_refused(tmp_path):
    def write(path, weight):
        save_checkpoint(path, arch="bmode_unet", arch_config={"width": 1}, train_config={}, metrics={},
                        state_dict={"enc.weight": weight, "norm.count": torch.tensor([3], dtype=torch.long)})
        return path

    good = write(tmp_path / "good.pt", torch.ones(2, 3))
    assert torch.equal(read_checkpoint(good, "bmode_unet")["state_dict"]["enc.weight"], torch.ones(2, 3))
    for bad_value, dtype in ((math.nan, torch.float32), (math.inf, torch.float64), (-math.inf, torch.bfloat16)):
        w = torch.ones(2, 3, dtype=dtype)
        w[1, 2] = bad_value
        path = write(tmp_path / "bad.pt", w)
        with pytest.raises(CheckpointError, match=rf"checkpoint {path}: tensor 'enc.weight' holds 1 NaN/inf value\(s\) of 6"):
            read_checkpoint(path, "bmode_unet")


def test_usable_dir_creates_and_probes(tmp_path):
    out = usable_dir(tmp_path / "a" / "b")
    assert out.is_dir() and list(out.iterdir()) == []  # the probe file is gone
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(NotADirectoryError, match=f"output folder {afile} is an existing file"):
        usable_dir(afile)
    with pytest.raises(OSError, match=f"output folder {afile / 'sub'} cannot be created or written: Not a directory"):
        usable_dir(afile / "sub")
    with pytest.raises(OSError, match="cannot be created or written"):
        usable_dir("/proc/russ_sim_out")


@pytest.mark.parametrize("command", [["run", "--quiet", "--no-record"], ["sweep", "motion", "--episodes", "1"]],
                         ids=["run", "sweep"])
def test_a_bad_out_fails_before_any_work(tmp_path, no_work, command):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile, afile / "sub", Path("/proc/russ_sim_out")):
        with pytest.raises(SystemExit) as stop:
            main([*command, "--out", str(out)])
        assert str(stop.value.code).startswith(f"russ-sim {command[0]}: --out: output folder {out}")
    assert not no_work
    assert afile.read_text() == "x"
    out = tmp_path / "new" / "dir"
    with pytest.raises(Reached):  # a good folder is made and the work starts
        main([*command, "--out", str(out)])
    assert out.is_dir() and not os.listdir(out)
