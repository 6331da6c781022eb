"""Attach the robot, probe and phantom files to the scene file with `mujoco.MjSpec`.

Nothing is copied: each part stays in its own file and is attached at a mount site of
`envs/scene.xml`, keeping the names of the contract (joint1…joint7, flange, probe,
phantom, skin…, aruco, kinect) unprefixed.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np

from russ_sim import paths



@dataclass(frozen=True)
class SceneConfig:
    """What goes into the scene.

    with_probe: mount the probe holder on the flange (False gives the bare robot, as for
        the DH test). with_phantom: put the arm phantom on the table.
    tissue_stiffness: N/m of the compliant skin surface (None keeps the phantom file's).
    articulated: the forearm as a body of its own, turning about the elbow
        (russ_sim.scene.articulated); False keeps the phantom one rigid body.
    """

    with_probe: bool = True
    with_phantom: bool = True
    articulated: bool = False
    tissue_stiffness: float | None = None
    timestep: float = 0.001

    def __post_init__(self) -> None:
        if self.tissue_stiffness is not None and not (self.tissue_stiffness > 0 and np.isfinite(self.tissue_stiffness)):
            raise ValueError(f"tissue_stiffness must be a positive finite N/m value or None, got {self.tissue_stiffness!r}")
        if self.articulated and not self.with_phantom:
            raise ValueError("articulated=True needs the phantom (with_phantom=True)")
        if not (0 < self.timestep <= 0.005):
            raise ValueError(f"timestep must be in (0, 0.005] s, got {self.timestep!r}")


_EMPTY_PREFIX = "Attaching a spec with an empty prefix"


@contextlib.contextmanager
def _quiet_empty_prefix():
    """MuJoCo warns that an empty prefix may hinder saving to XML. We keep the contract's
    unprefixed names and never save the composed spec, so drop exactly that message;
    every other MuJoCo warning still reaches stderr."""
    previous = mujoco.get_mju_user_warning()

    def handler(msg: str) -> None:
        if not msg.startswith(_EMPTY_PREFIX):
            print(f"MuJoCo warning: {msg}", file=sys.stderr)

    mujoco.set_mju_user_warning(handler)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_EMPTY_PREFIX)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _attach(site: mujoco.MjsSite, child: mujoco.MjSpec, body: str) -> None:
    with _quiet_empty_prefix():
        site.attach_body(child.body(body), "", "")


def build_spec(config: SceneConfig = SceneConfig()) -> mujoco.MjSpec:
    """The composed (uncompiled) scene spec (an articulated one is finished after
    compiling: build_model)."""
    scene = mujoco.MjSpec.from_file(str(paths.require(paths.ENVS_DIR / "scene.xml")))
    scene.option.timestep = config.timestep
    robot = mujoco.MjSpec.from_file(str(paths.require(paths.IIWA14_DIR / "iiwa14.xml")))
    _attach(scene.site("robot_mount"), robot, "base")
    if config.with_probe:
        probe = mujoco.MjSpec.from_file(str(paths.require(paths.IIWA14_DIR / "probe_holder.xml")))
        _attach(scene.site("flange"), probe, "probe_holder")
    if config.with_phantom:
        phantom = mujoco.MjSpec.from_file(str(paths.require(paths.PHANTOM_DIR / "arm_phantom.xml")))
        _attach(scene.site("phantom_mount"), phantom, "phantom")
        if config.tissue_stiffness is not None:
            scene.joint("tissue_indentation").stiffness[0] = config.tissue_stiffness
        if config.articulated:
            from russ_sim.scene.articulated import add_forearm

            add_forearm(scene)
    return scene


def build_model(config: SceneConfig = SceneConfig()) -> mujoco.MjModel:
    """Compile the scene. The `home` keyframe holds the robot's home posture."""
    spec = build_spec(config)
    with _quiet_empty_prefix():
        model = spec.compile()
    if config.articulated:
        from russ_sim.phantom import ArmPhantom
        from russ_sim.scene.articulated import split_compiled

        split_compiled(model, ArmPhantom().params.elbow_x)
    return model


def reset_to_home(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Keyframe `home` (iiwa14.xml; attached with the robot): robot at home, tissue at rest,
    phantom at its mount pose; forward kinematics done."""
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)


# Where a scan starts and where case 1 retracts to: the `home` posture turned by joint 1
# to the robot's left, out of the camera's line of sight to the table (no robot pixel in
# the arm's bounding box at 512×384; the arm must be seen whole for the registration).
PARK_JOINT1 = np.pi / 2


def park_robot(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """From `home` (call reset_to_home first): joint 1 at PARK_JOINT1, at rest; forward
    kinematics done."""
    data.qpos[model.jnt_qposadr[model.joint("joint1").id]] = PARK_JOINT1
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
