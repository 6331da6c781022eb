"""The paper's pipeline as a policy over the env's observations."""

from russ_sim.policy.motion_aware import Event, MotionAwarePolicy, Phase

__all__ = ["Event", "MotionAwarePolicy", "Phase"]
