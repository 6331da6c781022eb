"""The main job's episode: run_episode (env + MotionAwarePolicy), its ground-truth metrics
and its outputs (summary.json, volume, plot, Rerun recording)."""

from russ_sim.episode.metrics import episode_summary
from russ_sim.episode.outputs import print_summary, write_outputs
from russ_sim.episode.runner import GROUND_TRUTH_INFO, EpisodeResult, hand_eye, policy_info, run_episode

__all__ = ["GROUND_TRUTH_INFO", "EpisodeResult", "episode_summary", "hand_eye", "policy_info", "print_summary",
           "run_episode", "write_outputs"]
