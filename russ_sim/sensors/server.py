"""The env's sensors in a second process: cameras and the ultrasound probe render frames of
state snapshots there, while the env's process steps the physics and the caller's policy.

Why a process: on a 2-core CPU the synchronous loop leaves the second core mostly idle,
and threads do not fill it (they contend for Python's lock and the libraries' thread
pools: a sensor thread measured 0.69-0.76x against 0.99x synchronous). A frame is then
observed one of its sensor's frame periods after its exposure (TaskConfig.sensor_latency_frames = 1).

The server builds its own copy of the scene (`build_model()`): edits of the env's model at
run time are not seen here. Frames come back through shared memory, one job at a time.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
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


def _serve(conn, camera, still, us, segmentation, names) -> None:
    """The server's loop: ("render", state, ticks, seeds) → frames into shared memory."""
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one core here; the env's process has the other
    try:
        import mujoco

        from russ_sim.scene import build_model
        from russ_sim.sensors.camera import RGBDCamera
        from russ_sim.sensors.ultrasound import UltrasoundProbe
        from russ_sim.threads import set_compute_threads

        set_compute_threads(1)
        model = build_model()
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
        msg = conn.recv()
        if msg[0] == "stop":
            break
        try:
            _, stream, (t, qpos, mocap_pos, mocap_quat), seed = msg
            data.time, data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = t, qpos, mocap_pos, mocap_quat
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            if stream == "us":
                b = probe.render(data)
                view["us_image"][:], view["us_vessel"][:], view["us_coupled"][:] = b.image, b.vessel_mask, b.coupled
                time_s = b.time
            else:
                f = cams[stream].capture(data, np.random.default_rng(seed),
                                         segmentation=segmentation and stream == "camera")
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


class SensorServer:
    """The sensor process of one env. Streams "camera", "still" and "us" each hold at most
    one job: `submit(stream, state, seed)`, later `collect(stream)` → RGBDFrame / BModeFrame."""

    STREAMS = ("camera", "still", "us")

    def __init__(self, camera: CameraConfig | None, still: CameraConfig | None, us: UltrasoundConfig,
                 segmentation: bool, K_camera: np.ndarray | None, K_still: np.ndarray | None) -> None:
        self._layout = _layout(camera, still, us, segmentation)
        self._blocks = {k: SharedMemory(create=True, size=max(1, int(np.prod(s)) * np.dtype(d).itemsize))
                        for k, (s, d) in self._layout.items()}
        self._view = _views(self._blocks, self._layout)
        self._K = {"camera": K_camera, "still": K_still}
        self._segmentation = segmentation
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, name="russ_sim-sensors", daemon=True,
                                 args=(child, camera, still, us, segmentation,
                                       {k: b.name for k, b in self._blocks.items()}))
        self._proc.start()
        child.close()
        self._in_flight: set[str] = set()
        self._done: dict[str, float] = {}  # replies read while waiting for another stream
        msg = self._conn.recv()
        if msg[0] != "ready":
            self._cleanup()
            raise RuntimeError(f"the sensor process failed to start:\n{msg[1]}")

    def submit(self, stream: str, state: tuple, seed: int = 0) -> None:
        if stream in self._in_flight:
            raise RuntimeError(f"collect() the last {stream!r} frame first")
        self._conn.send(("render", stream, state, seed))
        self._in_flight.add(stream)

    def collect(self, stream: str):
        if stream not in self._in_flight:
            raise RuntimeError(f"no {stream!r} frame submitted")
        while stream not in self._done:
            kind, which, payload = self._conn.recv()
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
        try:
            for stream in list(self._in_flight):
                self.collect(stream)
            if self._proc.is_alive():
                self._conn.send(("stop",))
            self._proc.join(timeout=10)
        finally:
            self._cleanup()

    def _cleanup(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
        for b in self._blocks.values():
            b.close()
            b.unlink()
        self._blocks = {}
