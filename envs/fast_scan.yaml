# Faster preset of motion_aware_scan for CPU-only machines and tests. It LOWERS THE
# SENSOR RATES below the real system's: Kinect 14.3 fps (paper 30), ultrasound 25 fps
# (paper 50), confidence map once a second; the Dice lag is 3 frames (0.21 s) to match.
name: fast_scan
moves: 1
move_window_s: [14.0, 30.0]
move_case: 1
control_hz: 100.0
ultrasound_fps: 25.0
camera_fps: 15.0
dice_lag_frames: 3
confidence_every_s: 1.0
still_every_s: 2.0
