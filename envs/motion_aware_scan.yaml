# russ_sim/MotionAwareScan-v0: the paper's scan with one random phantom move during the
# sweep (110 x 140 mm, up to 80 deg about the vertical), case 1 (robot leaves the view).
# Every key is a TaskConfig field (russ_sim/config.py); gym.make(id, key=value) overrides.
name: motion_aware_scan
moves: 1
move_window_s: [14.0, 30.0]
move_duration_s: [1.0, 2.0]
move_translation_m: [0.110, 0.140]
move_rotation_deg: 80.0
move_case: 1
control_hz: 100.0
ultrasound_fps: 50.0
camera_fps: 30.0
