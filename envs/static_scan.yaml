# russ_sim/StaticScan-v0: the same scan with the phantom left in place (no moves).
name: static_scan
moves: 0
control_hz: 100.0
ultrasound_fps: 50.0
camera_fps: 30.0
