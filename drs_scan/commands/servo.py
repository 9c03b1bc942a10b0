"""servo's commands: ``drs line``, ``drs estop``, ``drs jacobian collect|fit|eval`` and
``drs bench servo``.

``drs line U1 V1 U2 V2`` publishes a :class:`~common.schemas.Target` on ``keys.target``; with
``--wait`` it follows ``keys.servo_status`` until the line is done, aborted or rejected and prints
the outcome as JSON (exit 0 done, 1 aborted/rejected/timed out). ``drs estop`` publishes
:class:`~common.schemas.EStop` on ``keys.estop`` (``--release`` clears the latch).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
import uuid
from pathlib import Path
from typing import Any

from ..client import ServiceMissing, add_discover_option, cli_bus, service_bus, wait_for_services
from ._bench_registry import add_bench, emit_json


def bus_config(args: argparse.Namespace) -> Any:
    """Bus settings of a CLI client (:func:`drs_scan.client.cli_bus_config`; kept for commands
    that use it: a new one joins with :func:`drs_scan.client.service_bus`)."""
    from ..client import cli_bus_config

    return cli_bus_config(args)


# ---------------------------------------------------------------------------- drs line


def cmd_line(args: argparse.Namespace) -> int:
    """Publish a target line once servo is on the bus; optionally wait for its outcome."""
    from common.schemas import Target
    from services.servo.config import TargetLimits
    from services.servo.target import validate_target

    target = Target([args.u1, args.v1], [args.u2, args.v2], args.speed_mm_s,
                    args.id or f"line-{uuid.uuid4().hex[:8]}", args.sample)
    if not args.no_check:
        validate_target(target, TargetLimits())  # servo checks again; this only fails early
    with service_bus(args, ["servo"]) as (bus, keys):
        status = bus.subscribe(keys.servo_status, capacity=4096)
        bus.publish(keys.target, target)
        print(json.dumps({"published": target.line_id, "start_px": target.start_px, "end_px": target.end_px,
                          "speed_mm_s": target.speed_mm_s}))
        if not args.wait:
            return 0
        outcome = wait_outcome(status, target.line_id, args.timeout_s)
    print(json.dumps(outcome))
    return 0 if outcome["outcome"] == "done" else 1


def _wait_wall(cond: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not cond():
        time.sleep(0.05)


def wait_outcome(status_inbox: Any, line_id: str, timeout_s: float) -> dict[str, Any]:
    """Follow servo status until ``line_id`` is done/aborted or rejected (wall-time timeout: a
    client waiting for a process). Returns ``{"outcome", "line_id", "reason", "stage", ...}``."""
    from common import codec
    from common.schemas import ServoStatus, Stage

    decoder = codec.DecodeCounter()
    started = False
    last: ServoStatus | None = None
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        rx = status_inbox.recv(timeout_s=min(left, 0.5))
        if rx is None:
            continue
        st = decoder.decode(rx.key, rx.payload, ServoStatus)
        if st is None:
            continue
        last = st
        if st.refuses(line_id):
            return {"outcome": "rejected", "line_id": line_id, "reason": st.reason, "stage": st.stage,
                    "refusal": st.refusal}
        if st.line_id != line_id:
            continue
        if st.stage in (Stage.APPROACH, Stage.SCAN, Stage.RETRACT, Stage.LIFT):
            started = True
        if started and st.stage in (Stage.DONE, Stage.ABORTED):
            out = {"outcome": st.stage, "line_id": line_id, "reason": st.reason, "stage": st.stage,
                   "progress": st.progress, "stamp_ns": st.stamp_ns}
            if st.rows:  # an area: its rows and how much of the raster was done
                out.update(rows=st.rows, passes=st.passes, area_done=st.area_done)
            return out
    return {"outcome": "timeout", "line_id": line_id, "reason": f"no outcome within {timeout_s} s",
            "stage": last.stage if last else ""}


# ---------------------------------------------------------------------------- drs estop


def cmd_estop(args: argparse.Namespace) -> int:
    """Engage (default) or release the latched e-stop once robot_io is on the bus; sent even
    when it is not seen within ``--discover-s`` (then the command fails, saying so)."""
    from common.bus import QoS
    from common.schemas import EStop

    msg = EStop(engage=not args.release, reason=args.reason, source="drs-cli")
    missing: ServiceMissing | None = None
    with cli_bus(args) as (bus, keys, where):
        try:
            wait_for_services(bus, keys, ["robot_io"], args.discover_s, where)
        except ServiceMissing as exc:
            missing = exc
        for _ in range(args.repeat):  # a few copies: an e-stop must not be lost to a fresh link
            bus.publish(keys.estop, msg, QoS.CONTROL)
            time.sleep(0.05)
    print(json.dumps({"estop": "released" if args.release else "engaged", "reason": args.reason,
                      "robot_io_seen": missing is None}))
    if missing is not None:
        raise ServiceMissing(f"e-stop sent, but {missing}")
    return 0


# ---------------------------------------------------------------------------- drs jacobian


def cmd_collect(args: argparse.Namespace) -> int:
    """Record exploratory motions (twin over the bus, or the fake plant in-process)."""
    from tqdm import tqdm

    from services.servo.jacobian.collect import BusLink, ExploreConfig, PlantLink, collect

    cfg = ExploreConfig(episodes=args.episodes, segments_per_episode=args.segments, seed=args.seed,
                        x_m=list(args.x_m), y_m=list(args.y_m), height_mm=list(args.height_mm),
                        speed_m_s=[args.speed_mm_s[0] / 1000, args.speed_mm_s[1] / 1000])
    bar = tqdm(range(cfg.episodes), desc="jacobian episodes", unit="ep")
    meta = {"source": args.source, "seed": args.seed, "episodes": args.episodes}
    if args.source == "fake":
        from services.servo.plant import FakePlant, PlantConfig

        data, raw = collect(PlantLink(FakePlant(PlantConfig(seed=args.seed))), cfg, iter(bar))
    else:
        with service_bus(args, ["robot_io"]) as (bus, keys):  # perception may be the oracle
            link = BusLink(bus, keys)
            if args.reset:
                link.reset()
            data, raw = collect(link, cfg, iter(bar))
    path = data.save(args.out, raw, meta)
    print(json.dumps({"out": str(path), "samples": len(data), "episodes": int(len(set(data.episode.tolist())))}))
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    """Fit an estimator on a data file; report held-out metrics; save the model (+ .json)."""
    from services.servo.jacobian import fit_estimator, save_estimator
    from services.servo.jacobian.dataset import JacobianData, evaluate

    data = JacobianData.load(args.data)
    train, test = data.split(args.holdout, args.seed)
    est = fit_estimator(args.method, train.s, train.s_dot, train.v, train.x, n_clusters=args.clusters,
                        temperature=args.temperature, blend=args.blend, seed=args.seed,
                        light_model=args.light_model, rank=args.lls_rank, fit=args.lls_fit)
    result = {"method": args.method, "data": str(args.data), "train": evaluate(est, train),
              "heldout": evaluate(est, test) if len(test) else None, "clusters": args.clusters,
              "temperature": args.temperature, "blend": args.blend, "lls_rank": args.lls_rank,
              "lls_fit": args.lls_fit,
              "command": "drs " + " ".join(sys.argv[1:])}
    path = save_estimator(est, args.out, meta={"data": args.data, "heldout": json.dumps(result["heldout"])})
    Path(str(path) + ".json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """Prediction metrics of a saved model on a data file."""
    from services.servo.jacobian import load_estimator
    from services.servo.jacobian.dataset import JacobianData, evaluate

    est = load_estimator(args.model)
    data = JacobianData.load(args.data)
    out = {"model": args.model, "method": est.method, **evaluate(est, data)}
    if args.vs_camera:
        from common.config import load_config
        from common.service import DEPLOY_DIR
        from services.servo.config import ServoConfig
        from services.servo.jacobian.dataset import compare_inverse
        from services.servo.service import configured_camera_estimator

        cam = configured_camera_estimator(load_config(ServoConfig, DEPLOY_DIR / "servo.yaml").jacobian)
        out["vs_configured_camera"] = compare_inverse(est, cam, data)
    print(json.dumps(out))
    return 0


# ---------------------------------------------------------------------------- drs bench servo


def cmd_bench(args: argparse.Namespace) -> int:
    """Closed loop on the fake plant for each estimator: seed-style metrics and the controller's
    cost per control step."""
    import numpy as np

    from common.schemas import Stage, Target
    from services.servo import closed_loop
    from services.servo.config import ServoConfig
    from services.servo.controller import ServoController
    from services.servo.jacobian import fit_estimator
    from services.servo.jacobian.collect import ExploreConfig, PlantLink, collect
    from services.servo.plant import FakePlant, PlantConfig

    data, _ = collect(PlantLink(FakePlant(PlantConfig(seed=100))), ExploreConfig(episodes=args.episodes, seed=100))
    logging.getLogger("services.servo").setLevel(logging.WARNING)  # one line per stage change is noise here
    rng = np.random.default_rng(args.seed)
    trials = []  # the same start poses and lines for every method
    for _ in range(args.trials):
        start = [rng.uniform(0.57, 0.63), rng.uniform(-0.03, 0.03), 0.1 + rng.uniform(0.005, 0.035)]
        a = np.array([rng.uniform(0.585, 0.615), rng.uniform(-0.02, 0.02), 0.1])
        trials.append((start, a, a + np.array([0.02, rng.uniform(-0.01, 0.01), 0.0])))
    out: dict[str, Any] = {"trials": args.trials, "plant": "services.servo.plant.FakePlant (defaults)",
                           "data_samples": len(data), "methods": {}}
    for method in ("gmm-lls", "kmeans-lls", "analytic"):
        est = fit_estimator(method, data.s, data.s_dot, data.v, data.x)
        runs = []
        tick_s: list[float] = []
        for i, (start, a, b) in enumerate(trials):
            plant = FakePlant(PlantConfig(seed=i, start_pos_m=start))
            ctl = ServoController(ServoConfig(), est, wall_clock=plant_clock(plant))
            ctl.set_robot_alive(True)
            p0, p1 = plant.camera.project(a), plant.camera.project(b)
            t0 = time.perf_counter()
            tr = closed_loop.run(ctl, plant, Target([float(x) for x in p0], [float(x) for x in p1], 5.0), 40.0)
            tick_s.append((time.perf_counter() - t0) / max(len(tr.t_s), 1))
            runs.append(closed_loop.metrics(tr))
        ok = [r for r in runs if r["final_stage"] == Stage.DONE]

        def agg(key: str, fn: Any, rows: list[dict] = ok) -> float | None:
            vals = [r[key] for r in rows if key in r]
            return float(fn(vals)) if vals else None

        out["methods"][method] = {
            "success_rate": len(ok) / len(runs),
            "approach_time_s_median": agg("approach_time_s", np.median),
            "approach_time_s_p90": agg("approach_time_s", lambda v: np.percentile(v, 90)),
            "approach_end_err_px_max": agg("approach_end_err_px", np.max),
            "approach_end_height_mm_absmax": agg("approach_end_height_mm", lambda v: np.max(np.abs(v))),
            "scan_err_tip_px_mean": agg("scan_err_tip_px_mean", np.mean),
            "scan_err_tip_px_p90": agg("scan_err_tip_px_p90", np.mean),
            "scan_err_light_px_mean": agg("scan_err_light_px_mean", np.mean),
            "scan_err_light_px_p90": agg("scan_err_light_px_p90", np.mean),
            "scan_speed_mm_s_mean": agg("scan_speed_mm_s_mean", np.mean),
            "scan_speed_mm_s_std": agg("scan_speed_mm_s_std", np.mean),
            "closed_loop_step_us_median": float(np.median(tick_s) * 1e6),
        }
    emit_json(out, args.json)
    return 0


def plant_clock(plant: Any) -> Any:
    """The fake plant's clock as a wall clock (the benchmark runs in lock-step)."""
    return lambda: plant.t_ns / 1e9


# ---------------------------------------------------------------------------- registration


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``line``, ``estop``, ``jacobian`` and ``bench servo``."""
    p = sub.add_parser("line", help="send a target line to servo (image pixels)")
    for name in ("u1", "v1", "u2", "v2"):
        p.add_argument(name, type=float)
    p.add_argument("--speed-mm-s", type=float, default=5.0)
    p.add_argument("--id", default="", help="line id (default: a random one)")
    p.add_argument("--sample", default="", help="sample id (selects the mixer tuning)")
    p.add_argument("--wait", action="store_true", help="wait for done/aborted and print the outcome")
    p.add_argument("--timeout-s", type=float, default=600.0,
                   help="--wait limit (wall time; a line took over 180 s at a load average of 50)")
    add_discover_option(p)
    p.add_argument("--no-check", action="store_true", help="send even if it fails validation (testing)")
    p.set_defaults(func=cmd_line)

    p = sub.add_parser("estop", help="engage (or --release) the latched emergency stop")
    p.add_argument("--release", action="store_true")
    p.add_argument("--reason", default="operator")
    p.add_argument("--repeat", type=int, default=3, help="copies to publish, 50 ms apart")
    add_discover_option(p, 5.0)
    p.set_defaults(func=cmd_estop)

    j = sub.add_parser("jacobian", help="image-Jacobian data and models")
    jsub = j.add_subparsers(dest="jacobian_cmd", required=True, metavar="ACTION")
    c = jsub.add_parser("collect", help="record exploratory motions (D_x, D_s)")
    c.add_argument("--out", default="data/jacobian/explore.npz")
    c.add_argument("--source", choices=("bus", "fake"), default="bus",
                   help="bus: robot_io + perception over Zenoh (robot_io with "
                        "safety.require_servo_liveliness=false); fake: the in-process fake plant")
    c.add_argument("--episodes", type=int, default=30)
    c.add_argument("--segments", type=int, default=10, help="velocity segments per episode")
    c.add_argument("--x-m", type=float, nargs=2, default=[0.55, 0.65])
    c.add_argument("--y-m", type=float, nargs=2, default=[-0.05, 0.05])
    c.add_argument("--height-mm", type=float, nargs=2, default=[-1.0, 35.0])
    c.add_argument("--speed-mm-s", type=float, nargs=2, default=[5.0, 20.0])
    c.add_argument("--reset", action="store_true", help="reset robot_io first")
    c.add_argument("--seed", type=int, default=0)
    add_discover_option(c)
    c.set_defaults(func=cmd_collect)
    f = jsub.add_parser("fit", help="fit an inverse-Jacobian model")
    f.add_argument("--method", choices=("gmm-lls", "kmeans-lls", "analytic"), required=True)
    f.add_argument("--data", required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--clusters", type=int, default=8)
    f.add_argument("--temperature", type=float, default=1.0, help="GMM-LLS softmax temperature (seed: 1)")
    f.add_argument("--blend", choices=("softmax", "posterior"), default="softmax")
    f.add_argument("--lls-rank", type=int, choices=(3, 4), default=3, help="rank of an inverse LLS fit")
    f.add_argument("--lls-fit", choices=("forward", "inverse"), default="forward",
                   help="forward: fit ṡ ≈ J v and pseudo-invert (unbiased); inverse: v ≈ X ṡ (the seed's)")
    f.add_argument("--light-model", choices=("surface", "rigid"), default="surface")
    f.add_argument("--holdout", type=float, default=0.2, help="fraction of episodes held out")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=cmd_fit)
    e = jsub.add_parser("eval", help="prediction metrics of a model on a data file")
    e.add_argument("--model", required=True)
    e.add_argument("--data", required=True)
    e.add_argument("--vs-camera", action="store_true",
                   help="also compare J⁺ with the analytic model of the configured (exact) camera")
    e.set_defaults(func=cmd_eval)

    b = add_bench(sub, "servo", "closed loop on the fake plant for each Jacobian estimator", cmd_bench)
    b.add_argument("--trials", type=int, default=10)
    b.add_argument("--episodes", type=int, default=20, help="exploration episodes for fitting")
    b.add_argument("--seed", type=int, default=0)
