"""The paper's experiments as resumable sweeps (`russ-sim sweep`) and their reports."""

from russ_sim.experiments.paper import EXPERIMENTS, Experiment
from russ_sim.experiments.sweep import finished, read_results, run_sweep

__all__ = ["EXPERIMENTS", "Experiment", "finished", "read_results", "run_sweep"]
