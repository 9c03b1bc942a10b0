"""Oracle perception and closed-loop trials on the twin (test and evaluation tools).

- ``drs sim oracle [--set key=value ...] [--listen EP]``: the oracle perception process
  (:mod:`drs_scan.oracle`): truth in, perception-like features and height out.
- ``drs sim twin-up``: launch robot_io on the twin with its cameras off, the oracle as perception
  and (unless ``--no-servo``) servo, on free loopback ports; print the endpoints and stay up until
  SIGINT/SIGTERM (e.g. for ``drs --connect ... jacobian collect``, with ``--no-servo``).
- ``drs sim twin-trials``: the same system, then :func:`drs_scan.trials.run_trials` on each sample;
  writes ``summary.json`` (campaign figures, per-trial rows, the command) and ``series.npz``.
- ``drs sim twin-report SUMMARY.json ...``: markdown table rows of such campaigns (the tables of
  ``docs/servo.md``), the failed trials, and optionally k-means cluster switching.

robot_io and servo run under supervisord (:mod:`drs_scan.launch`, ``drs up``'s launcher) in a run
directory of their own; the oracle is a subprocess of this command (it is not one of the
system's programs). Per-service settings: ``--robot-set``, ``--servo-set``, ``--oracle-set``.
The old top-level names (``drs oracle``, ``drs twin-up``, ...) are kept as aliases.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._groups import add_sim

log = logging.getLogger(__name__)

SAMPLES = ("liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class TwinSystem:
    """What to launch: robot_io on the twin (cameras off), the oracle, optionally servo."""

    run_dir: str
    servo: bool = True
    real_time_factor: float = 1.0
    truth_hz: float = 100.0
    robot_set: list[str] = field(default_factory=list)
    servo_set: list[str] = field(default_factory=list)
    oracle_set: list[str] = field(default_factory=list)
    ready_timeout_s: float = 120.0
    robot_nice: int = 10
    """Niceness added to robot_io's control-loop thread: when the machine is short of CPU the
    simulated world (robot time) slows down first, not servo and perception, which the twin's
    robot clock allows (its bus threads keep their priority, so twists still arrive on time)."""
    control_nice: int = -5
    """Niceness added to every thread of servo and the oracle: small, latency-bound processes
    (a few % of a core each), so a busy machine does not starve them of the next time slice.
    Negative values need the privilege to raise priority; without it they are skipped."""

    def robot_args(self) -> list[str]:
        """robot_io's overrides: sim backend, cameras off, pacing, truth rate, liveliness."""
        sets = ["backend=sim", "scene.enabled=false", "wrist.enabled=false",
                f"real_time_factor={self.real_time_factor}", f"truth_hz={self.truth_hz}"]
        if not self.servo:
            sets.append("safety.require_servo_liveliness=false")
        return [a for s in sets + self.robot_set for a in ("--set", s)]


@contextmanager
def twin_system(spec: TwinSystem) -> Iterator[Any]:
    """Launch the system; yields the :class:`drs_scan.launch.LaunchConfig` (its endpoints)."""
    from common.bus import ZenohBus
    from common.keys import Keys

    from .. import launch

    lcfg = launch.load_launch_config()
    lcfg.run_dir = spec.run_dir
    lcfg.ports = {s: _free_port() for s in launch.SERVICES}
    lcfg.services = ["robot_io"] + (["servo"] if spec.servo else [])
    lcfg.ready_timeout_s = spec.ready_timeout_s
    lcfg.extra_args = {"robot_io": " ".join(spec.robot_args()),
                       "servo": " ".join(a for s in spec.servo_set for a in ("--set", s))}
    logs = Path(spec.run_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, DRS_ZENOH_CONNECT=",".join(lcfg.endpoints()), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "drs_scan.oracle", "--listen", f"tcp/127.0.0.1:{lcfg.ports['perception']}",
           *[a for s in spec.oracle_set for a in ("--set", s)]]
    launch.Supervisor(lcfg).shutdown()  # a supervisord left over in this run directory
    sup = None
    with (logs / "oracle.log").open("ab") as oracle_log:
        oracle = subprocess.Popen(cmd, env=env, stdout=oracle_log, stderr=subprocess.STDOUT)
        try:
            sup = launch.up(lcfg)
            launch.renice(sup.pid("robot_io"), spec.robot_nice, all_threads=False)
            if spec.servo:
                launch.renice(sup.pid("servo"), spec.control_nice, all_threads=True)
            launch.renice(oracle.pid, spec.control_nice, all_threads=True)
            with ZenohBus(launch.client_bus_config(lcfg)) as bus:
                launch.wait_alive(bus, Keys(), ["oracle"], spec.ready_timeout_s)
            log.info("twin system up in %s (oracle pid %d)", spec.run_dir, oracle.pid)
            yield lcfg
        finally:
            oracle.terminate()
            try:
                oracle.wait(timeout=10)
            except subprocess.TimeoutExpired:
                log.error("oracle (pid %d) did not stop on SIGTERM: killing it", oracle.pid)
                oracle.kill()
                oracle.wait(timeout=10)
            if sup is not None:
                sup.shutdown()
            else:
                launch.Supervisor(lcfg).shutdown()


def _system_from_args(args: argparse.Namespace, servo: bool) -> TwinSystem:
    return TwinSystem(run_dir=args.run_dir, servo=servo, real_time_factor=args.rtf, truth_hz=args.truth_hz,
                      robot_set=args.robot_set, servo_set=args.servo_set, oracle_set=args.oracle_set)


# ---------------------------------------------------------------------------- commands


def cmd_oracle(args: argparse.Namespace) -> int:
    """Run the oracle perception process."""
    from ..oracle import main

    argv = [a for s in args.set for a in ("--set", s)]
    for ep in args.connect:
        argv += ["--connect", ep]
    for ep in args.listen:
        argv += ["--listen", ep]
    return main(argv)


def cmd_twin_up(args: argparse.Namespace) -> int:
    """Launch and stay up until SIGINT/SIGTERM."""
    from common.service import stop_event_on_signals

    stop = stop_event_on_signals()
    with twin_system(_system_from_args(args, servo=not args.no_servo)) as lcfg:
        print(json.dumps({"connect": lcfg.endpoints(), "run_dir": str(Path(lcfg.run_dir).resolve()),
                          "servo": not args.no_servo}), flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def cmd_twin_trials(args: argparse.Namespace) -> int:
    """Launch, run the trials on each sample, write the summary and the raw series."""
    from common.bus import ZenohBus

    from .. import launch
    from ..client import SystemClient
    from ..evaluation import h_star_of, servo_config
    from ..trials import TrialConfig, TrialRecord, run_trials, save_series, summary

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tcfg = TrialConfig(trials=args.trials, seed=args.seed, speed_mm_s=args.speed_mm_s)
    servo = servo_config(args.servo_set)
    started = time.monotonic()
    per_sample: dict[str, list[TrialRecord]] = {}

    def progress(rec: TrialRecord) -> None:
        row = rec.row()
        print(json.dumps({k: row[k] for k in ("line_id", "success", "reason", "servo_reason", "approach_time_s",
                                              "approach_end_px", "approach_height_err_mm", "track_err_tip_px_mean",
                                              "speed_mm_s_std")}), flush=True)

    with twin_system(_system_from_args(args, servo=True)) as lcfg, \
            ZenohBus(launch.client_bus_config(lcfg)) as bus:
        client = SystemClient(bus)
        client.robot("reset", seed=args.twin_seed)
        for sample in args.samples:
            per_sample[sample] = run_trials(client, sample, tcfg, h_star_mm=h_star_of(servo, sample), progress=progress)
    records = [r for recs in per_sample.values() for r in recs]
    result = {"command": "drs " + " ".join(sys.argv[1:]), "wall_s": round(time.monotonic() - started, 1),
              "trial_config": vars(tcfg), "servo_set": args.servo_set, "oracle_set": args.oracle_set,
              "robot_set": args.robot_set, "real_time_factor": args.rtf,
              "all": summary(records), "samples": {s: summary(r) for s, r in per_sample.items()}}
    (out / "summary.json").write_text(json.dumps(result, indent=2, default=_jsonable) + "\n")
    save_series(records, out / "series.npz")
    brief = {k: v for k, v in result["all"].items() if k != "rows"}
    print(json.dumps(brief, default=_jsonable))
    return 0


def _fmt(x: Any, digits: int = 2) -> str:
    return "–" if x is None or x != x else f"{x:.{digits}f}"


def clean_speed(series_npz: Path, rows: list[dict[str, Any]]) -> tuple[float, float, int]:
    """Scan speed (mm/s) mean and std pooled over the trials in which robot_io's watchdog never
    tripped (servo or the bus kept up with the robot clock), and how many trials those are."""
    import numpy as np

    from ..metrics import window_speeds_mm_s

    z = np.load(series_npz)
    speeds = []
    for r in rows:
        if r.get("watchdog_s", 0) > 0:
            continue
        lid = r["line_id"]
        scan = z[f"{lid}/stage"] == "scan"
        if scan.sum() > 2:
            speeds.append(window_speeds_mm_s(z[f"{lid}/t_s"][scan], z[f"{lid}/tip_pos_m"][scan]))
    if not speeds:
        return float("nan"), float("nan"), 0
    cat = np.concatenate(speeds)
    return float(cat.mean()), float(cat.std()), len(speeds)


def report_row(name: str, a: dict[str, Any], clean: tuple[float, float, int] | None = None) -> str:
    """One markdown table row of a campaign summary (:func:`drs_scan.trials.summary`)."""
    wd = sum(1 for r in a.get("rows", []) if r.get("watchdog_s", 0) > 0)
    cells = [name, f"{round(a['success_rate'] * a['trials'])}/{a['trials']}",
             f"{_fmt(a['approach_time_s']['median'])} / {_fmt(a['approach_time_s']['p90'])}",
             f"{_fmt(a['approach_end_px']['median'])} / {_fmt(a['approach_end_px']['max'])}",
             f"{_fmt(a['approach_height_err_mm']['median'])} / {_fmt(a['approach_height_err_mm']['max'])}",
             f"{_fmt(a['track_err_px']['tip']['mean'])} / {_fmt(a['track_err_px']['tip']['p90'])}",
             f"{_fmt(a['track_err_px']['light']['mean'])} / {_fmt(a['track_err_px']['light']['p90'])}",
             f"{_fmt(a['speed_mm_s']['mean'])} / {_fmt(a['speed_mm_s']['std'])}", str(wd)]
    if clean is not None:
        cells.append(f"{_fmt(clean[0])} / {_fmt(clean[1])} ({clean[2]})")
    return "| " + " | ".join(cells) + " |"


REPORT_HEADER = ("| run | success | approach s median / p90 | end px median / max | height err mm median / max "
                 "| tip px mean / p90 | light px mean / p90 | speed mm/s mean / std | watchdog trials "
                 "| speed without watchdog trials (n) |\n|---|---|---|---|---|---|---|---|---|---|")


def kmeans_switches(series_npz: str | Path, model: str | Path) -> dict[str, Any]:
    """Per trial: how often the nearest k-means centre changes along the true feature trajectory
    (approach and scan), and the longest run of back-and-forth switches (the seed's border
    oscillation: A → B → A within 0.3 s)."""
    import numpy as np

    from services.servo.jacobian import load_estimator

    est = load_estimator(model)
    centres = est.to_arrays()["centres"]
    z = np.load(series_npz)
    out: dict[str, Any] = {}
    for lid in sorted({k.split("/")[0] for k in z.files}):
        t, stage = z[f"{lid}/t_s"], z[f"{lid}/stage"]
        s = np.hstack([z[f"{lid}/tip_px"], z[f"{lid}/light_px"]])
        active = np.isin(stage, ("approach", "scan"))
        if not active.any():
            continue
        lab = np.argmin(((s[active, None, :] - centres[None]) ** 2).sum(-1), 1)
        tt = t[active]
        sw = np.flatnonzero(np.diff(lab) != 0) + 1
        back = sum(1 for i, j in zip(sw[:-1], sw[1:], strict=False) if lab[j] == lab[i - 1] and tt[j] - tt[i] < 0.3)
        out[lid] = {"switches": int(len(sw)), "back_and_forth": int(back), "clusters": sorted(set(lab.tolist()))}
    return out


def approach_end_height(series_npz: Path, line_id: str) -> tuple[float, float]:
    """Median and minimum true contact height (mm) over the last second of a trial's approach."""
    import numpy as np

    z = np.load(series_npz)
    t, stage, h = z[f"{line_id}/t_s"], z[f"{line_id}/stage"], z[f"{line_id}/contact_height_mm"]
    app = stage == "approach"
    if not app.any():
        return float("nan"), float("nan")
    last = app & (t >= t[app].max() - 1.0)
    return float(np.median(h[last])), float(np.min(h[last]))


def _run_name(summary_path: str) -> str:
    d = Path(summary_path).parent
    return d.parent.name if d.name == "out" else d.name


def cmd_twin_report(args: argparse.Namespace) -> int:
    """Markdown table rows of campaign summaries (and k-means switching, if asked)."""
    print(REPORT_HEADER)
    for path in args.summaries:
        res = json.loads(Path(path).read_text())
        name = args.names.pop(0) if args.names else _run_name(path)
        series = Path(path).parent / "series.npz"
        print(report_row(name, res["all"], clean_speed(series, res["all"]["rows"])))
        if args.per_sample:
            for sample, a in res["samples"].items():
                print(report_row(f"{name}: {sample}", a, clean_speed(series, a["rows"])))
    for path in args.summaries:
        res = json.loads(Path(path).read_text())
        series = Path(path).parent / "series.npz"
        for r in res["all"]["rows"]:
            if not r["success"]:
                h = approach_end_height(series, r["line_id"])
                print(f"- {_run_name(path)} {r['line_id']}: {r['reason']} (servo: {r['servo_reason']}; "
                      f"height over the approach's last second {_fmt(h[0])} mm (min {_fmt(h[1])}), "
                      f"min {r['min_height_mm']} mm, max force {r['max_force_n']} N)")
    if args.kmeans_model:
        for path in args.summaries:
            sw = kmeans_switches(Path(path).parent / "series.npz", args.kmeans_model)
            print(json.dumps({"summary": path, "kmeans_switches": sw}))
    return 0


def _jsonable(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-able: {type(x).__name__}")


# ---------------------------------------------------------------------------- registration


def _system_options(p: argparse.ArgumentParser, run_dir: str) -> None:
    p.add_argument("--run-dir", default=run_dir, help="supervisord run directory (logs)")
    p.add_argument("--rtf", type=float, default=1.0, help="robot_io real-time factor (0 = unpaced)")
    p.add_argument("--truth-hz", type=float, default=100.0, help="robot_io truth rate (robot time)")
    p.add_argument("--robot-set", action="append", default=[], metavar="KEY=VALUE", help="robot_io override")
    p.add_argument("--servo-set", action="append", default=[], metavar="KEY=VALUE", help="servo override")
    p.add_argument("--oracle-set", action="append", default=[], metavar="KEY=VALUE", help="oracle override")


def _oracle_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="OracleConfig override")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.set_defaults(func=cmd_oracle)


def _twin_up_options(p: argparse.ArgumentParser) -> None:
    _system_options(p, "runs/twin")
    p.add_argument("--no-servo", action="store_true",
                   help="no servo; robot_io moves without its token (Jacobian collection)")
    p.set_defaults(func=cmd_twin_up)


def _twin_trials_options(p: argparse.ArgumentParser) -> None:
    _system_options(p, "runs/twin-trials")
    p.add_argument("--out", default="runs/twin-trials/out", help="directory for summary.json and series.npz")
    p.add_argument("--samples", nargs="+", default=list(SAMPLES), choices=SAMPLES)
    p.add_argument("--trials", type=int, default=10, help="trials per sample")
    p.add_argument("--seed", type=int, default=0, help="seed of the lines and start poses")
    p.add_argument("--twin-seed", type=int, default=0, help="robot_io reset seed")
    p.add_argument("--speed-mm-s", type=float, default=5.0)
    p.set_defaults(func=cmd_twin_trials)


def _twin_report_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("summaries", nargs="+", help="summary.json files of drs sim twin-trials")
    p.add_argument("--names", nargs="*", default=[], help="row names (default: the directory names)")
    p.add_argument("--per-sample", action="store_true", help="a row per sample too")
    p.add_argument("--kmeans-model", default="", help="count k-means cluster switches along the trials")
    p.set_defaults(func=cmd_twin_report)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sim oracle``, ``sim twin-up``, ``sim twin-trials`` and ``sim twin-report`` (and
    their old top-level names as aliases)."""
    add_sim(sub, "oracle", "oracle perception: features and height from simulation truth (testing)",
            _oracle_options)
    add_sim(sub, "twin-up", "robot_io (twin, cameras off) + oracle perception (+ servo), until Ctrl-C",
            _twin_up_options)
    add_sim(sub, "twin-trials", "closed-loop approach + scan trials on the twin, oracle perception",
            _twin_trials_options)
    add_sim(sub, "twin-report", "markdown table of twin-trials summaries", _twin_report_options)
