"""Tissue classification and the margin map: ``drs train classifier``, ``drs map``.

- ``drs train classifier [--out models/tissue/classifier.npz]``: labelled twin spectra (sim
  spectrometer, margin scene on) → the scikit-learn pipeline, its metrics beside it (``.json``);
- ``drs map RECORDING --out DIR``: the margin map of a session (figure over the scene image,
  ``map.npz``, ``boundary.geojson``), also written into the session's MCAP (``--no-mcap``: not).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from .perception import _child_subparsers


def cmd_train(args: argparse.Namespace) -> int:
    """``drs train classifier``."""
    from services.spectro.tissue_data import DataConfig, train

    cfg = DataConfig(per_tissue=args.per_tissue)
    command = "drs " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "drs train classifier"
    metrics = train(args.out, cfg, n_components=args.components, command=command)
    print(json.dumps({k: metrics[k] for k in ("test", "classes", "total_s")}, indent=2, sort_keys=True))
    print(f"drs: classifier written to {args.out} (metrics: {args.out}.json)")
    return 0


def cmd_map(args: argparse.Namespace) -> int:
    """``drs map``."""
    from ..map_output import map_session
    from ..margin_map import MapConfig

    cfg = MapConfig(cell_mm=args.cell_mm, mask_mm=args.mask_mm, stages=args.stage or ["scan"],
                    line_ids=args.line_id or [])
    m, paths = map_session(args.recording, args.out, model_path=args.model, cfg=cfg, write_mcap=not args.no_mcap)
    n = len(m.points["ood"])
    print(f"drs: map of {n} spectra on {m.sample_frame} ({int(m.points['ood'].sum())} OOD), "
          f"{len(m.boundary_mm)} boundary line(s)")
    print("\n".join(f"{k}: {v}" for k, v in paths.items()))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``train classifier`` and ``map``."""
    from ..map_output import DEFAULT_MODEL

    tr = _child_subparsers(sub, "train", "train networks", "train_task")
    p = tr.add_parser("classifier", help="train the tissue classifier on labelled twin spectra (about a minute)")
    p.add_argument("--out", default=DEFAULT_MODEL, help="model file (.npz; metrics in FILE.json)")
    p.add_argument("--per-tissue", type=int, default=600, help="in-contact training spectra per tissue class")
    p.add_argument("--components", type=int, default=12, help="PCA components")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("map", help="margin map of a session: tissue classes, haemoglobin, boundary over the scene")
    p.add_argument("recording", help="session MCAP (from the recorder)")
    p.add_argument("--out", required=True, help="output directory (map.png, map.npz, boundary.geojson)")
    p.add_argument("--model", default=DEFAULT_MODEL, help="tissue classifier (drs train classifier)")
    p.add_argument("--cell-mm", type=float, default=0.25, help="grid cell (sample frame, mm)")
    p.add_argument("--mask-mm", type=float, default=1.6, help="leave cells farther than this from a spectrum empty")
    p.add_argument("--stage", action="append", default=None, help="stages of the spectra to map (default scan)")
    p.add_argument("--line-id", action="append", default=None,
                   help="map only this target's spectra (an area id; repeatable; default: all)")
    p.add_argument("--no-mcap", action="store_true", help="do not write the map into the recording")
    p.set_defaults(func=cmd_map)
