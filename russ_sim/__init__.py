"""russ_sim: a MuJoCo digital twin of motion-aware robotic ultrasound (Jiang et al., TIM 2022)."""

__version__ = "0.1.0"
