# How `drs up` launches the system on one host (drs_scan/launch.py: LaunchConfig).
run_dir: runs/current
services: [robot_io, perception, servo, spectro, recorder]
ports: {robot_io: 7447, perception: 7448, servo: 7449, spectro: 7450, recorder: 7451, oracle: 7452}
cores_per_service: 2
ready_timeout_s: 60.0
