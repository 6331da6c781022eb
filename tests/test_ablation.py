"""Ablations: the switches are task settings (the paper's global Dice trigger among them),
and `russ-sim sweep --set/--grid` runs arms on the same seeds with a paired report."""

import numpy as np
import pytest

from russ_sim.config import ConfigError, TaskConfig
from russ_sim.perception import MotionTrigger
from russ_sim.policy.motion_aware import trigger_config


def _shift_along(mode: str) -> list:
    """Trigger checks of an arm-shaped mask that is still for 4 frames, then shifted 10 px
    along its long axis (the move Eq. 6 on the whole mask is least sensitive to)."""
    tc = trigger_config(TaskConfig(trigger_mode=mode), 0.01)
    arm = np.zeros((120, 400), bool)
    arm[50:70, 20:380] = True
    moved = np.roll(arm, 10, axis=1)
    trig = MotionTrigger(lambda rgb: None, tc)
    frames = [arm] * (tc.lag_frames + tc.average_frames + 1) + [moved] * (tc.lag_frames + 2)
    return [trig.update_masks(m, None) for m in frames]


def test_trigger_mode_global_is_the_papers_whole_mask_rule():
    seg = trigger_config(TaskConfig(), 0.01)
    plain = trigger_config(TaskConfig(trigger_mode="global"), 0.01)
    assert seg.mode == "segments" and seg.average_frames == 3  # 0.1 s at 33 fps
    assert plain.mode == "global" and plain.average_frames == 1
    assert (plain.threshold, plain.lag_frames) == (seg.threshold, seg.lag_frames)
    # whole mask: a 10 px shift of a 360 px arm keeps C_d = 1 - 10/360 > 0.95: no stop;
    # per slice: the end slices see the whole shift and the trigger stops the robot
    g, s = _shift_along("global"), _shift_along("segments")
    assert min(c.dice for c in g if np.isfinite(c.dice)) == pytest.approx(1 - 10 / 360, abs=1e-6)
    assert not any(c.triggered for c in g)
    assert any(c.triggered for c in s)
    with pytest.raises(ConfigError, match=r"trigger_mode='paper' is not valid: must be one of \('segments', 'global'\)"):
        TaskConfig(trigger_mode="paper")
