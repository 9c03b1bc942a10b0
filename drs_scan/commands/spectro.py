"""Spectrometer commands: ``drs calibrate``, ``drs compare``, ``drs spectro ...``, ``drs bench spectro``.

- ``drs calibrate dark|white``: ask the running spectro service to take a reference;
- ``drs compare --manual FILES --auto FILES [--out DIR]``: the seed's Table II and Fig. 8;
- ``drs spectro simulate --sample S --height-mm H [--force-n F] --json FILE``: one processed
  spectrum from the sim forward model;
- ``drs spectro status``: the service's status; ``drs spectro figures --out DIR``: the model
  figures of ``docs/spectro.md``;
- ``drs spectro build-lut [--contact-photons N] [--air-photons N] [--out FILE]``: the Monte Carlo
  reflectance table (pmcxcl, extra ``mc``);
- ``drs spectro reflectance --mua-mm A --musp-mm S [--core-diameter-mm D] [--sds-mm S] --json FILE``:
  the probe's reflectance from the table;
- ``drs bench spectro --json FILE``: processing throughput and end-to-end acquisition rate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ..client import add_discover_option
from ._bench_registry import add_bench, emit_json


def _query(args: argparse.Namespace, command: str, request_args: dict[str, Any]) -> int:
    """Ask ``drs/spectro/cmd/<command>`` once spectro is on the bus; print the reply as JSON; 0
    if ok, 1 if refused."""
    from common.schemas import Request

    from ..client import service_bus

    with service_bus(args, ["spectro"]) as (bus, keys):
        reply = bus.query(keys.spectro_cmd(command), Request(command, request_args), timeout_s=args.timeout_s)
    if not reply.ok:
        print(f"drs: {command} refused: {reply.error}", file=sys.stderr)
        return 1
    print(json.dumps(reply.data, indent=2, sort_keys=True))
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``drs calibrate dark|white``."""
    request: dict[str, Any] = {"kind": args.kind}
    if args.averages is not None:
        request["averages"] = args.averages
    return _query(args, "calibrate", request)


def cmd_status(args: argparse.Namespace) -> int:
    """``drs spectro status``."""
    return _query(args, "status", {})


def cmd_compare(args: argparse.Namespace) -> int:
    """``drs compare``: per-sample metrics table and plots."""
    from services.spectro.analysis import compare_files, markdown_table, write_report

    results = compare_files(args.manual, args.auto, manual_stage=args.stage, auto_stage=args.auto_stage,
                            keep_saturated=args.keep_saturated, manual_fallback=args.stage == "manual",
                            grid_step_nm=args.grid_step_nm)
    paths = write_report(results, args.out)
    print(markdown_table(results))
    print("\n".join(f"{k}: {v}" for k, v in paths.items()))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    """``drs spectro simulate``: one spectrum of the forward model, processed as the service does."""
    from services.spectro.scenarios import simulate_one

    result = simulate_one(args.sample, args.height_mm, args.force_n, xy_mm=(args.x_mm, args.y_mm),
                          seed=args.seed, noise=not args.no_noise, integration_time_us=args.integration_time_us)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result) + "\n")
    print(f"{args.sample} at {args.height_mm} mm, {args.force_n} N: intensity {result['intensity']:.4f}, "
          f"{len(result['wavelength_nm'])} channels -> {args.json}")
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    """``drs spectro figures``: regenerate the model figures (PNG) into ``--out``."""
    from services.spectro.figures import write_figures

    for path in write_figures(args.out, seed=args.seed):
        print(path)
    return 0


def cmd_build_lut(args: argparse.Namespace) -> int:
    """``drs spectro build-lut``: run the white Monte Carlo and write the reflectance table."""
    from services.spectro.mc_build import BuildSpec, MonteCarloUnavailable, build_table

    spec = BuildSpec(photons={"contact": args.contact_photons, "air": args.air_photons}, batches=args.batches,
                     na=args.na, n_probe_face=args.probe_face_n, seed=args.seed)
    try:
        meta = build_table(spec, Path(args.out), progress=lambda line: print(line, flush=True))
    except MonteCarloUnavailable as exc:
        print(f"drs: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"out": args.out, "seconds": meta["seconds"], "boundaries": meta["boundaries"]}, indent=2))
    return 0


def cmd_reflectance(args: argparse.Namespace) -> int:
    """``drs spectro reflectance``: fibre-averaged reflectance and collected fraction in contact."""
    from services.spectro.mc_table import TableError
    from services.spectro.probe_model import contact_reflectance

    try:
        result = contact_reflectance(args.mua_mm, args.musp_mm, core_diameter_mm=args.core_diameter_mm,
                                     sds_mm=args.sds_mm, table_path=args.table)
    except (TableError, ValueError) as exc:
        print(f"drs: {exc}", file=sys.stderr)
        return 1
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(f"mu_a {args.mua_mm} /mm, mu_s' {args.musp_mm} /mm: R {result['fibre_averaged_r_mm2']:.5g} /mm^2, "
          f"collected {result['collected_fraction']:.4g} -> {args.json}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """``drs bench spectro``."""
    from services.spectro.bench import run_bench

    emit_json(run_bench(duration_s=args.duration_s, rate_hz=args.rate_hz), args.json)
    return 0


def _default_table() -> Path:
    from services.spectro.mc_table import DEFAULT_TABLE_PATH

    return DEFAULT_TABLE_PATH


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate``, ``compare``, ``spectro`` and ``bench spectro``."""
    p = sub.add_parser("calibrate", help="take a dark or white reference on the running spectro service")
    p.add_argument("kind", choices=["dark", "white"], help="dark: light off; white: probe on the Spectralon tile")
    p.add_argument("--averages", type=int, default=None, help="exposures to average (default: service config)")
    p.add_argument("--timeout-s", type=float, default=30.0, help="how long to wait for the reply (s)")
    add_discover_option(p)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("compare", help="compare manual and automatic spectra per sample (seed Table II, Fig. 8)")
    p.add_argument("--manual", nargs="+", required=True, metavar="FILE", help="recordings of manual scans")
    p.add_argument("--auto", nargs="+", required=True, metavar="FILE", help="recordings of robotic scans")
    p.add_argument("--out", default="runs/compare", help="output directory (Markdown, JSON, PNG)")
    p.add_argument("--stage", default="manual",
                   help="stage of the manual spectra to use (default manual; 'any' for all)")
    p.add_argument("--auto-stage", default="scan", help="stage of the automatic spectra to use (default scan)")
    p.add_argument("--keep-saturated", action="store_true", help="also use spectra flagged saturated")
    p.add_argument("--grid-step-nm", type=float, default=None,
                   help="resample onto a uniform grid first (default: the device's pixels)")
    p.set_defaults(func=cmd_compare)

    sp = sub.add_parser("spectro", help="spectrometer tools").add_subparsers(dest="spectro_cmd", required=True,
                                                                             metavar="CMD")
    p = sp.add_parser("simulate", help="one processed spectrum from the sim forward model")
    p.add_argument("--sample", required=True,
                   choices=["liver_phantom", "stomach_phantom", "rump_steak", "lamb_liver", "table"])
    p.add_argument("--height-mm", type=float, required=True, help="contact height: 0 standard, < 0 pressed in")
    p.add_argument("--force-n", type=float, default=0.0, help="contact force, N")
    p.add_argument("--x-mm", type=float, default=0.0, help="surface point in the sample frame, mm")
    p.add_argument("--y-mm", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--integration-time-us", type=int, default=20000)
    p.add_argument("--no-noise", action="store_true", help="noise-free detector")
    p.add_argument("--json", required=True, metavar="FILE")
    p.set_defaults(func=cmd_simulate)

    p = sp.add_parser("status", help="status of the running spectro service")
    p.add_argument("--timeout-s", type=float, default=10.0, help="how long to wait for the reply (s)")
    add_discover_option(p)
    p.set_defaults(func=cmd_status)

    p = sp.add_parser("figures", help="write the forward-model figures (docs/img/spectro_*.png)")
    p.add_argument("--out", default="docs/img")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_figures)

    p = sp.add_parser("build-lut", help="build the Monte Carlo reflectance table (needs pmcxcl: extra 'mc')")
    p.add_argument("--contact-photons", type=int, default=1_500_000, help="photons, tissue against the probe face")
    p.add_argument("--air-photons", type=int, default=500_000, help="photons, tissue against air (out of contact)")
    p.add_argument("--batches", type=int, default=10, help="independent runs per boundary (for the errors)")
    p.add_argument("--na", type=float, default=0.22, help="fibre numerical aperture")
    p.add_argument("--probe-face-n", type=float, default=1.46, help="refractive index of the probe face")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=str(_default_table()), help="table file (.npz)")
    p.set_defaults(func=cmd_build_lut)

    p = sp.add_parser("reflectance", help="the probe's reflectance in contact from the Monte Carlo table")
    p.add_argument("--mua-mm", type=float, required=True, help="absorption coefficient, 1/mm")
    p.add_argument("--musp-mm", type=float, required=True, help="reduced scattering coefficient, 1/mm")
    p.add_argument("--core-diameter-mm", type=float, default=None, help="fibre core diameter (default: config)")
    p.add_argument("--sds-mm", type=float, default=None, help="source-detector centre distance (default: config)")
    p.add_argument("--table", default=None, help="table file (default: the shipped one)")
    p.add_argument("--json", required=True, metavar="FILE")
    p.set_defaults(func=cmd_reflectance)

    p = add_bench(sub, "spectro", "spectral processing throughput and end-to-end acquisition rate", cmd_bench)
    p.add_argument("--duration-s", type=float, default=3.0, help="wall seconds of each acquisition run")
    p.add_argument("--rate-hz", type=float, default=20.0, help="configured acquisition rate")
