"""Arm phantom: analytic geometry, generated files ("CT", meshes, heightfield)."""

from russ_sim.phantom.geometry import LABELS, ArmPhantom, PhantomParams

__all__ = ["LABELS", "ArmPhantom", "PhantomParams"]
