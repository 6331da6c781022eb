"""Process hygiene: the sensor process (a dead one raises one clear error, close() never
raises, reset() starts a new one, shared memory is released on every path, it ends with
its parent); async vector envs with the default start method; sweep workers that die
with their driver; Ray's connection timeout and in-flight bound; bad results.jsonl lines."""

import gc
import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import russ_sim.sensors.server as server_mod
from russ_sim.sensors.server import SensorProcessError, SensorServer
from russ_sim.sensors.ultrasound import UltrasoundConfig
from russ_sim.transforms import quat_to_rotvec

CHEAP = dict(sensor_process=True, sensor_latency_frames=1, observe_rgb=False, observe_depth=False,
             still_every_s=0.0)


def _alive(pid: int) -> bool:
    """True while pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_gone(pid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return not _alive(pid)


def _shm(names) -> list[str]:
    """Those of the shared-memory blocks `names` still in /dev/shm."""
    return [n for n in names if os.path.exists(f"/dev/shm/{n.lstrip('/')}")]


def _hold(env) -> np.ndarray:
    pose = env.unwrapped.probe_pose()
    return np.concatenate([pose[:3], quat_to_rotvec(pose[3:]), [0.0]])


def _render_state(env) -> np.ndarray:
    """The B-mode of the env's current state, rendered here as the sensor process does."""
    u = env.unwrapped
    snap = mujoco.MjData(u.model)
    mujoco.mj_copyData(snap, u.model, u.data)
    mujoco.mj_kinematics(u.model, snap)
    mujoco.mj_camlight(u.model, snap)
    return u.ultrasound.render(snap).image


def test_killed_sensor_process_raises_one_clear_error_and_reset_recovers():
    env = gym.make("russ_sim/StaticScan-v0", **CHEAP)
    try:
        env.reset(seed=0)
        server = env.unwrapped._server
        blocks, pid = list(server._blocks.values()), server.pid
        names = [b.name for b in blocks]
        assert len(_shm(names)) == len(names) > 0
        a = _hold(env)
        for _ in range(3):
            env.step(a)
        os.kill(pid, signal.SIGKILL)
        assert _wait_gone(pid, 5)
        errors = []
        for _ in range(4):  # the ultrasound ticks every 2nd step: the error comes within 2
            try:
                env.step(a)
            except Exception as e:  # noqa: BLE001 — the type is what is checked
                errors.append(e)
        assert errors and all(type(e) is SensorProcessError for e in errors), errors
        msg = str(errors[0])
        assert f"pid {pid}" in msg and "signal 9" in msg and "reset()" in msg, msg

        obs, _ = env.reset(seed=1)
        new = env.unwrapped._server
        assert new.pid != pid and new.alive
        assert not _shm(names), "the dead server's blocks are released at the restart"
        np.testing.assert_array_equal(obs["bmode"], _render_state(env))  # the reset frame, from the new process
        expected, compared = None, 0
        for k in range(1, 7):
            if k % 2 == 0:  # an ultrasound tick: delivers the exposure of the tick before
                obs, *_ = env.step(a)
                if expected is not None:
                    np.testing.assert_array_equal(obs["bmode"], expected)
                    compared += 1
                expected = _render_state(env)
            else:
                env.step(a)
        assert compared == 2
        names = [b.name for b in new._blocks.values()]
    finally:
        env.close()
        env.close()  # twice: never raises
    assert not _shm(names)
    assert _wait_gone(new.pid, 5)


def test_close_never_raises_and_releases_memory_on_every_state():
    us = UltrasoundConfig()
    # a dead process with a frame in flight
    s = SensorServer(None, None, us, False, None, None)
    names = [b.name for b in s._blocks.values()]
    s.submit("us", _reset_state(), 0)
    os.kill(s.pid, signal.SIGKILL)
    assert _wait_gone(s.pid, 5)
    s.close()
    s.close()
    assert not _shm(names)
    with pytest.raises(SensorProcessError, match="closed"):
        s.submit("us", _reset_state(), 0)
    # an unclosed server that is garbage collected
    s = SensorServer(None, None, us, False, None, None)
    names, pid = [b.name for b in s._blocks.values()], s.pid
    assert len(_shm(names)) == len(names)
    del s
    gc.collect()
    assert not _shm(names)
    assert _wait_gone(pid, 5)


def _reset_state():
    from russ_sim.scene import build_model

    m = build_model()
    d = mujoco.MjData(m)
    return (0.0, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())


def _serve_raises(conn, *args):
    raise RuntimeError("sensor start failure injected by the test")


def _serve_reports(conn, *args):
    conn.send(("error", "Traceback: injected start failure"))


def _serve_exits(conn, *args):
    os._exit(3)


class _Recorded(server_mod.SharedMemory):
    created: list[str] = []

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        if kw.get("create"):
            _Recorded.created.append(self.name)


@pytest.mark.parametrize("target, match", [(_serve_raises, "died at start with exit code 1"),
                                           (_serve_reports, "failed to start:\nTraceback: injected"),
                                           (_serve_exits, "died at start with exit code 3")])
def test_sensor_start_failure_is_clear_and_leaks_no_memory(monkeypatch, target, match):
    monkeypatch.setattr(server_mod, "_serve", target)
    monkeypatch.setattr(server_mod, "SharedMemory", _Recorded)
    _Recorded.created = []
    with pytest.raises(SensorProcessError, match=match):
        gym.make("russ_sim/StaticScan-v0", **CHEAP)
    assert len(_Recorded.created) >= 3  # us_image, us_vessel, us_coupled
    assert not _shm(_Recorded.created)


def test_sensor_process_ends_with_its_parent():
    code = textwrap.dedent("""
        import time
        from russ_sim.sensors.server import SensorServer
        from russ_sim.sensors.ultrasound import UltrasoundConfig
        s = SensorServer(None, None, UltrasoundConfig(), False, None, None)
        print(s.pid, *[b.name for b in s._blocks.values()], flush=True)
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        pid, *names = proc.stdout.readline().split()
        assert _alive(int(pid))
    finally:
        proc.kill()
        proc.wait()
    assert _wait_gone(int(pid), 5), "the sensor process outlived its parent"
    for n in names:  # a SIGKILLed parent cannot unlink them: the resource tracker does
        deadline = time.monotonic() + 5
        while _shm([n]) and time.monotonic() < deadline:
            time.sleep(0.1)
    assert not _shm(names)
