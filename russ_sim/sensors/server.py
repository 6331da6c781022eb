"""The env's sensors in a second process: cameras and the ultrasound probe render frames of
state snapshots there, while the env's process steps the physics and the caller's policy.

Why a process: on a 2-core CPU the synchronous loop leaves the second core mostly idle,
and threads do not fill it (they contend for Python's lock and the libraries' thread
pools: a sensor thread measured 0.69-0.76x against 0.99x synchronous). A frame is then
observed one of its sensor's frame periods after its exposure (TaskConfig.sensor_latency_frames = 1).

The server builds its own copy of the scene (`build_model(scene)`, the env's SceneConfig):
edits of the env's model at run time are not seen here (an articulated arm's bend is: it is
the forearm's mocap pose, part of every state). Frames come back through shared memory, one job at a time.

Failures: a sensor process that dies (killed, crashed) makes the next submit/collect raise
SensorProcessError; close() never raises; the env's reset() starts a new process. The
shared-memory blocks are unlinked on every path (close, failed start, garbage collection
of an unclosed server), and the process ends itself when the env's process dies.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
import traceback
import weakref
from multiprocessing.shared_memory import SharedMemory

import numpy as np

from russ_sim.sensors.camera import CameraConfig, RGBDFrame
from russ_sim.sensors.ultrasound import BModeFrame, UltrasoundConfig


def _layout(camera: CameraConfig | None, still: CameraConfig | None, us: UltrasoundConfig,
            segmentation: bool) -> dict[str, tuple[tuple[int, ...], str]]:
    out = {}
    for name, cfg in (("camera", camera), ("still", still)):
        if cfg is not None:
            out[f"{name}_rgb"] = ((cfg.height, cfg.width, 3), "uint8")
            out[f"{name}_depth"] = ((cfg.height, cfg.width), "float32")
    if camera is not None and segmentation:
        out["camera_seg"] = ((camera.height, camera.width), "uint8")
    out["us_image"] = ((us.height, us.width), "uint8")
    out["us_vessel"] = ((us.height, us.width), "bool")
    out["us_coupled"] = ((us.width,), "bool")
    return out


def _views(blocks: dict[str, SharedMemory], layout) -> dict[str, np.ndarray]:
    return {k: np.ndarray(shape, dtype=dt, buffer=blocks[k].buf) for k, (shape, dt) in layout.items()}


START_TIMEOUT_S = 120.0  # building the scene and the renderers takes ~3 s; a loaded machine more
REPLY_TIMEOUT_S = 60.0  # a frame takes milliseconds: a process silent this long is hung
PARENT_POLL_S = 0.5


class SensorProcessError(RuntimeError):
    """The sensor process died or failed to start; the env's reset() starts a new one."""


def _exit_with_parent(parent_pid: int) -> None:
    """End this process when the env's process is gone: a thread polls the parent pid
    (a parent-death signal would fire when the creating thread ends, not the process)."""
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="russ_sim-sensors-parent-watch", daemon=True).start()


def _serve(conn, camera, still, us, segmentation, names, parent_pid: int, scene=None) -> None:
    """The server's loop: ("render", state, ticks, seeds) → frames into shared memory."""
    _exit_with_parent(parent_pid)
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one core here; the env's process has the other
    try:
        import mujoco

        from russ_sim.scene import build_model
        from russ_sim.sensors.camera import RGBDCamera
        from russ_sim.sensors.ultrasound import UltrasoundProbe
        from russ_sim.threads import set_compute_threads

        set_compute_threads(1)
        model = build_model() if scene is None else build_model(scene)
        data = mujoco.MjData(model)
        cams = {"camera": RGBDCamera(model, camera) if camera else None,
                "still": RGBDCamera(model, still) if still else None}
        probe = UltrasoundProbe(model, us)
        layout = _layout(camera, still, us, segmentation)
        blocks = {k: SharedMemory(name=n) for k, n in names.items()}
        view = _views(blocks, layout)
        conn.send(("ready",))
    except Exception:  # noqa: BLE001 — reported to the env, which raises it
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            msg = conn.recv()
        except EOFError:  # the env's end closed without a stop
            break
        if msg[0] == "stop":
            break
        try:
            _, stream, (t, qpos, mocap_pos, mocap_quat, exposure_start), seed = msg
            data.time, data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = t, qpos, mocap_pos, mocap_quat
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            if stream == "us":
                b = probe.render(data)
                view["us_image"][:], view["us_vessel"][:], view["us_coupled"][:] = b.image, b.vessel_mask, b.coupled
                time_s = b.time
            else:
                f = cams[stream].capture(data, np.random.default_rng(seed),
                                         segmentation=segmentation and stream == "camera", exposure_start=exposure_start)
                view[f"{stream}_rgb"][:] = f.rgb
                view[f"{stream}_depth"][:] = f.depth
                if f.segmentation is not None:
                    view["camera_seg"][:] = f.segmentation
                time_s = f.time
            conn.send(("done", stream, time_s))
        except Exception:  # noqa: BLE001 — reported to the env, which raises it
            conn.send(("error", stream, traceback.format_exc()))
    for cam in cams.values():
        if cam is not None:
            cam.close()
    for b in blocks.values():
        b.close()


def _release(res: dict) -> None:
    """Stop the process (if alive) and unlink the blocks; never raises. Shared by close()
    and the garbage-collection finalizer, so it holds no reference to the server. In a
    forked copy of the env's process it does nothing: the process and blocks are the
    original's."""
    if os.getpid() != res["owner"]:
        return
    proc, conn, blocks = res["proc"], res["conn"], res["blocks"]
    try:
        if proc is not None and proc.is_alive():
            try:
                conn.send(("stop",))
            except OSError:
                pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5)
    except (OSError, ValueError):
        pass  # a process object already closed
    try:
        conn.close()
    except OSError:
        pass
    for b in blocks.values():
        try:
            b.close()
        except (OSError, BufferError):
            pass  # a numpy view still exported: the mapping goes with its last view
        try:
            b.unlink()
        except FileNotFoundError:
            pass
    blocks.clear()


class SensorServer:
    """The sensor process of one env. Streams "camera", "still" and "us" each hold at most
    one job: `submit(stream, state, seed)`, later `collect(stream)` → RGBDFrame / BModeFrame.
    A dead process raises SensorProcessError there; make a new server to go on."""

    STREAMS = ("camera", "still", "us")

    def __init__(self, camera: CameraConfig | None, still: CameraConfig | None, us: UltrasoundConfig,
                 segmentation: bool, K_camera: np.ndarray | None, K_still: np.ndarray | None,
                 start_timeout_s: float = START_TIMEOUT_S, reply_timeout_s: float = REPLY_TIMEOUT_S,
                 scene=None) -> None:
        self._layout = _layout(camera, still, us, segmentation)
        self._K = {"camera": K_camera, "still": K_still}
        self._segmentation = segmentation
        self._in_flight: set[str] = set()
        self._done: dict[str, float] = {}  # replies read while waiting for another stream
        self._dead: str | None = None  # why the process is unusable, once it is
        self._reply_timeout_s = reply_timeout_s
        self._view: dict[str, np.ndarray] = {}
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._res = {"owner": os.getpid(), "proc": None, "conn": self._conn, "blocks": {}}
        self._blocks = self._res["blocks"]
        # registered before the first block exists: every later failure path unlinks them
        self._finalizer = weakref.finalize(self, _release, self._res)
        try:
            for k, (shape, dt) in self._layout.items():
                self._blocks[k] = SharedMemory(create=True, size=max(1, int(np.prod(shape)) * np.dtype(dt).itemsize))
            self._view = _views(self._blocks, self._layout)
            self._proc = self._res["proc"] = ctx.Process(
                target=_serve, name="russ_sim-sensors", daemon=True,
                args=(child, camera, still, us, segmentation, {k: b.name for k, b in self._blocks.items()},
                      os.getpid(), scene))
            self._proc.start()
            child.close()
            self._await_ready(start_timeout_s)
        except BaseException:
            child.close()
            self._view = {}
            self._finalizer()
            raise

    def _await_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._conn.poll(0.1):
            if not self._proc.is_alive():
                raise SensorProcessError(f"the sensor process (pid {self._proc.pid}) died at start "
                                         f"with exit code {self._proc.exitcode} before it was ready")
            if time.monotonic() > deadline:
                raise SensorProcessError(f"the sensor process (pid {self._proc.pid}) was not ready "
                                         f"within {timeout_s:.0f} s")
        try:
            msg = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(timeout=5)
            raise SensorProcessError(f"the sensor process (pid {self._proc.pid}) died at start "
                                     f"with exit code {self._proc.exitcode} before it was ready") from None
        if msg[0] != "ready":
            raise SensorProcessError(f"the sensor process failed to start:\n{msg[1]}")

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        """False once the process died or the server was closed."""
        return self._dead is None and bool(self._blocks) and self._proc.is_alive()

    def _died(self, cause: BaseException | str) -> SensorProcessError:
        self._proc.join(timeout=2)
        code = self._proc.exitcode
        if isinstance(cause, str):
            how = cause
        else:
            how = "is still running but its pipe broke" if code is None else (
                f"was killed by signal {-code}" if code < 0 else f"exited with code {code}")
            how += f" ({type(cause).__name__})"
        self._dead = (f"the sensor process (pid {self._proc.pid}) {how}; "
                      "its frames are lost: reset() the env to start a new sensor process")
        self._in_flight.clear()
        self._done.clear()
        return SensorProcessError(self._dead)

    def _check_usable(self) -> None:
        if self._dead is not None:
            raise SensorProcessError(self._dead)
        if not self._blocks:
            raise SensorProcessError("the sensor server is closed")

    def submit(self, stream: str, state: tuple, seed: int = 0) -> None:
        self._check_usable()
        if stream in self._in_flight:
            raise RuntimeError(f"collect() the last {stream!r} frame first")
        try:
            self._conn.send(("render", stream, state, seed))
        except OSError as e:  # BrokenPipeError, ConnectionResetError
            raise self._died(e) from None
        self._in_flight.add(stream)

    def collect(self, stream: str):
        self._check_usable()
        if stream not in self._in_flight:
            raise RuntimeError(f"no {stream!r} frame submitted")
        while stream not in self._done:
            try:
                if not self._conn.poll(self._reply_timeout_s):
                    self._proc.kill()  # hung: a new process replaces it at reset()
                    raise self._died(f"did not answer within {self._reply_timeout_s:g} s and was killed")
                kind, which, payload = self._conn.recv()
            except (EOFError, OSError) as e:
                raise self._died(e) from None
            if kind != "done":
                self._in_flight.discard(which)
                raise RuntimeError(f"the sensor process failed on a {which!r} frame:\n{payload}")
            self._done[which] = payload
        self._in_flight.discard(stream)
        t, v = self._done.pop(stream), self._view
        if stream == "us":
            return BModeFrame(t, v["us_image"].copy(), v["us_vessel"].copy(), v["us_coupled"].copy())
        seg = v["camera_seg"].copy() if stream == "camera" and self._segmentation else None
        return RGBDFrame(t, v[f"{stream}_rgb"].copy(), v[f"{stream}_depth"].copy(), seg, self._K[stream])

    def close(self) -> None:
        """Stop the process and release the shared memory; never raises (frames still in
        flight are dropped)."""
        self._in_flight.clear()
        self._done.clear()
        self._view = {}  # the numpy views must go before their blocks can close
        self._finalizer()
