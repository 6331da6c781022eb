"""Same seed ⇒ same episode, bit for bit: the golden episode (russ_sim.golden: one move,
its detection, re-registration and the e_mc check), run in fresh processes — inline on
one thread, and with the sensors in a second process on two threads — against the record
checked in from yet another process.

Regenerate the record on purpose after a change that moves a seeded result:
    python -m russ_sim.golden --write tests/golden/episode.json
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from russ_sim.golden import differences

GOLDEN = Path(__file__).parent / "golden" / "episode.json"
REGENERATE = "python -m russ_sim.golden --write tests/golden/episode.json"


def _in_subprocess(tmp_path: Path, sensors: str, threads: int) -> tuple[dict, subprocess.CompletedProcess]:
    out = tmp_path / f"{sensors}_{threads}.json"
    cmd = [sys.executable, "-m", "russ_sim.golden", "--sensors", sensors, "--threads", str(threads), "--json", str(out),
           "--check", str(GOLDEN)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert out.exists(), run.stderr[-3000:]
    return json.loads(out.read_text()), run


def test_golden_record_is_the_episode_it_claims():
    rec = json.loads(GOLDEN.read_text())
    s = rec["summary"]
    assert rec["seed"] == 0 and rec["task"] == "fast_scan"
    # the move happened, was seen, and the e_mc check let the robot resume
    assert s["moves_applied"] == 1 and s["moves_detected"] == 1 and s["resumed"] == [True], s["events"]
    assert s["false_stops"] == 0 and s["detection_delay_s"][0] <= 0.35
    assert abs(s["e_mc_mm"][0] - s["e_mc_true_mm"][0]) < 1.0
    assert rec["steps"] == round(rec["settings"]["episode_s"] * 100) - 1  # every 10 ms step after reset
    assert [c["t"] for c in rec["frame_checkpoints"]] == [float(k) for k in range(1, 20)]


@pytest.mark.slow
@pytest.mark.parametrize("sensors, threads", [("inline", 1), ("process", 2)])
def test_same_seed_same_episode_in_a_fresh_process(tmp_path, sensors, threads):
    other, run = _in_subprocess(tmp_path, sensors, threads)
    diff = differences(json.loads(GOLDEN.read_text()), other)
    assert not diff, (f"{sensors} sensors, {threads} thread(s): the episode differs from the golden record "
                      f"(if on purpose: {REGENERATE}):\n" + "\n".join(diff[:30]))
    assert run.returncode == 0 and "matches" in run.stdout, run.stdout[-2000:] + run.stderr[-2000:]  # --check agrees


_CONFIDENCE_DIGEST = """
import hashlib, numpy as np
from russ_sim.sensors.confidence import confidence_map
rng = np.random.default_rng(5)
img = np.clip(rng.rayleigh(60.0, (550, 375)), 0, 255)
img[180:260, 120:220] *= 0.1  # a dark lumen-like patch
img[:, :40] = 0.0  # uncoupled scanlines
c = confidence_map(img.astype(np.uint8))
from russ_sim.training.bmode_sweeps import BModeSweepRenderer
r, h = BModeSweepRenderer(((0, 60.0), (1, 55.0))), hashlib.sha256()
for seed in range(4):  # 48 frames: a rounding that differs moves ~1 pixel in 5 frames
    for frame in r.sweep(np.random.default_rng(seed), 12):
        h.update(frame.image.tobytes())
# a bent arm: B-mode frames over the elbow (pixels mapped back to rest) and the cut heightfields
import mujoco
from russ_sim.phantom.articulation import Articulation
from russ_sim.scene import SceneConfig, build_model, reset_to_home
from russ_sim.scene.articulated import ArmJoint, CutHeightfields, forearm_mocap_pose
from russ_sim.sensors.ultrasound import UltrasoundProbe
m = build_model(SceneConfig(articulated=True)); d = mujoco.MjData(m); reset_to_home(m, d)
d.mocap_pos[1], d.mocap_quat[1] = forearm_mocap_pose(d.mocap_pos[0], d.mocap_quat[0],
                                                     ArmJoint().elbow.forearm_transform(Articulation(25.0, -15.0)))
mujoco.mj_forward(m, d)
CutHeightfields(m).update(d)
h.update(m.hfield_data.tobytes())
probe, site, R = UltrasoundProbe(m), m.site("probe").id, d.xmat[m.body("phantom").id].reshape(3, 3)
for x in np.linspace(-0.02, 0.02, 8):
    d.site_xpos[site] = R @ np.array([x, 0.0, 0.058]) + d.xpos[m.body("phantom").id]
    d.site_xmat[site] = (R @ np.diag([1.0, -1.0, -1.0])).ravel()
    h.update(probe.render(d).image.tobytes())
print(hashlib.sha256(np.ascontiguousarray(c).tobytes()).hexdigest(), h.hexdigest())
"""


@pytest.mark.slow
def test_sensors_are_the_same_compiled_or_loaded_from_the_numba_cache(tmp_path):
    """The first process on a machine compiles the kernels, later ones load them from
    numba's disk cache: both must compute the same confidence map and B-mode frame, or a
    seed's episode would differ between the first run after an install and the next."""
    import os

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    digests = []
    for _ in range(2):  # the first run compiles into the empty cache, the second loads from it
        run = subprocess.run([sys.executable, "-c", _CONFIDENCE_DIGEST], capture_output=True, text=True, env=env,
                             timeout=900)
        assert run.returncode == 0, run.stderr[-3000:]
        digests.append(run.stdout.strip().splitlines()[-1])
    assert any((tmp_path / "numba").rglob("*.nbi")), "the first run wrote no numba cache"
    assert digests[0] == digests[1], digests
