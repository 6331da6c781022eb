"""Cartesian impedance control (Eq. 3) and the external-wrench estimate from joint torques."""

from russ_sim.control.impedance import (
    HOME_QPOS,
    Dynamics,
    ControlOutput,
    ControllerState,
    ImpedanceGains,
    Target,
    impedance_torques,
    robot_index,
)
from russ_sim.control.loop import ControlLoop, LoopStep
from russ_sim.control.wrench import WrenchEstimate, estimate_wrench, probe_contact_wrench

__all__ = [
    "HOME_QPOS", "ControlOutput", "ControllerState", "ImpedanceGains", "Target", "impedance_torques",
    "robot_index", "Dynamics", "ControlLoop", "LoopStep", "WrenchEstimate", "estimate_wrench", "probe_contact_wrench",
]
