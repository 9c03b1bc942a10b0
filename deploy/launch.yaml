# How `drs up` launches the system on one host (drs_scan/launch.py: LaunchConfig).
run_dir: runs/current
services: [robot_io, perception, servo, spectro, recorder, console]
# Zenoh listen ports (the console's web page is on deploy/console.yaml's `port`, 8470)
ports: {robot_io: 7447, perception: 7448, servo: 7449, spectro: 7450, recorder: 7451, oracle: 7452, console: 7453}
cores_per_service: 2
ready_timeout_s: 180.0   # on a loaded 2-core machine perception took more than 60 s to show its token
# niceness per program (`nice -n`): the twin's rendering, spectro and the recorder yield the
# cores to the loop's critical path, perception -> servo (docs/index.md, `drs bench latency`)
nice: {robot_io: 5, spectro: 10, recorder: 10, perception: -5, servo: -5}
