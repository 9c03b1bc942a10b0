# Session recorder (drs_scan/recorder.py: RecorderConfig).
out_dir: runs/current/recordings
file_name: ""
image_hz: 5.0
jpeg_quality: 85
fsync: false
