"""``drs map``'s outputs: the figure over the scene image, the map as data (``.npz``, GeoJSON),
and the map written into the session's MCAP (Foxglove: ``foxglove.Grid`` on ``/map/grid``,
``foxglove.GeoJSON`` on ``/map/boundary``, the figure as ``foxglove.CompressedImage`` on
``/map/image``)."""

from __future__ import annotations

import base64
import json
import logging
import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.mcap_log import McapLog, read_records  # noqa: E402

from .margin_map import MarginMap, save_npz  # noqa: E402

log = logging.getLogger(__name__)

CLASS_COLOURS = {"lamb_liver": "#8c564b", "tumour": "#d62728", "liver_phantom": "#ff7f0e",
                 "stomach_phantom": "#e377c2", "rump_steak": "#9467bd"}

GRID_SCHEMA = {"title": "foxglove.Grid", "type": "object", "properties": {
    "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
    "frame_id": {"type": "string"},
    "pose": {"type": "object"}, "column_count": {"type": "integer"},
    "cell_size": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}},
    "row_stride": {"type": "integer"}, "cell_stride": {"type": "integer"},
    "fields": {"type": "array", "items": {"type": "object"}},
    "data": {"type": "string", "contentEncoding": "base64"}}}
GEOJSON_SCHEMA = {"title": "foxglove.GeoJSON", "type": "object", "properties": {"geojson": {"type": "string"}}}
IMAGE_SCHEMA = {"title": "foxglove.CompressedImage", "type": "object", "properties": {
    "timestamp": {"type": "object"}, "frame_id": {"type": "string"},
    "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}}
FLOAT32 = 7
"""foxglove NumericType of a 32-bit float."""
GRID_FIELDS = ("intensity", "hb_index", "p_tumour", "class_index", "confidence")


def _class_rgba(m: MarginMap) -> np.ndarray:
    """(ny, nx, 4) colours of the class map, alpha = confidence (transparent where empty)."""
    from matplotlib.colors import to_rgba

    cls = m.fields["class_index"].astype(int)
    conf = np.nan_to_num(m.fields["confidence"], nan=0.0)
    colours = np.array([to_rgba(CLASS_COLOURS.get(c, "#7f7f7f")) for c in m.classes])
    rgba = colours[np.clip(cls, 0, len(m.classes) - 1)]
    rgba[..., 3] = np.where(cls >= 0, 0.25 + 0.5 * conf, 0.0)
    return rgba


def plot_map(m: MarginMap, scene_rgb: np.ndarray | None, path: Path, title: str = "",
             truth_mm: np.ndarray | None = None, region_mm: np.ndarray | None = None) -> None:
    """Left: the class map (alpha = confidence) over the scene image, boundary, path; right: the
    intensity, haemoglobin index and tumour probability in the sample frame."""
    fig, axes = plt.subplots(1, 4, figsize=(20, 5))
    ax = axes[0]
    if scene_rgb is not None:
        ax.imshow(scene_rgb)
    if m.grid_px is not None:
        rgba = _class_rgba(m).reshape(-1, 4)
        gp = m.grid_px.reshape(-1, 2)
        show = (rgba[:, 3] > 0) & np.isfinite(gp).all(1)
        ax.scatter(gp[show, 0], gp[show, 1], c=rgba[show], s=1.0, marker="s", linewidths=0, rasterized=True)
        px = m.points["tip_px"]
        ax.plot(px[:, 0], px[:, 1], "-", color="white" if scene_rgb is not None else "0.3", lw=0.5, alpha=0.8,
                label="scanned path")
        for i, ln in enumerate(m.boundary_px):
            ax.plot(ln[:, 0], ln[:, 1], "-", color="yellow", lw=1.5, label="boundary (p=0.5)" if i == 0 else None)
        finite = px[np.isfinite(px).all(1)]
        if len(finite):
            (u0, v0), (u1, v1) = finite.min(0) - 40, finite.max(0) + 40
            ax.set_xlim(u0, u1)
            ax.set_ylim(v1, v0)
        ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"class map over the scene {title}".strip())
    ext = (m.x_mm[0], m.x_mm[-1], m.y_mm[0], m.y_mm[-1])
    for ax, name, cmap, label in ((axes[1], "intensity", "viridis", "intensity mu_i"),
                                  (axes[2], "hb_index", "magma", "haemoglobin index"),
                                  (axes[3], "p_tumour", "coolwarm", "P(tumour)")):
        im = ax.imshow(m.fields[name], origin="lower", extent=ext, cmap=cmap)
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.plot(*m.points["xy_mm"].T, "-", color="k", lw=0.3, alpha=0.5)
        for ln in m.boundary_mm:
            ax.plot(ln[:, 0], ln[:, 1], "-", color="yellow" if name != "p_tumour" else "k", lw=1.2)
        if truth_mm is not None:
            ax.plot(truth_mm[:, 0], truth_mm[:, 1], "--", color="w", lw=0.8)
        if region_mm is not None:
            ax.plot(*np.vstack([region_mm, region_mm[:1]]).T, ":", color="c", lw=0.8)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_title(f"{label} (sample frame, mm)")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def grid_message(m: MarginMap, centre_m: tuple[float, float], stamp_ns: int) -> dict[str, Any]:
    """A ``foxglove.Grid`` of the map's fields in the robot (world) frame."""
    ny, nx = m.fields["intensity"].shape
    cell = float(m.x_mm[1] - m.x_mm[0]) / 1000.0 if len(m.x_mm) > 1 else 0.00025
    data = np.stack([m.fields[k].astype(np.float32) for k in GRID_FIELDS], -1)
    z = float(np.nanmedian(m.fields["tip_z_m"])) if np.isfinite(m.fields["tip_z_m"]).any() else 0.0
    return {
        "timestamp": {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9}, "frame_id": "world",
        "pose": {"position": {"x": centre_m[0] + m.x_mm[0] / 1000.0 - cell / 2,
                              "y": centre_m[1] + m.y_mm[0] / 1000.0 - cell / 2, "z": z},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "column_count": nx, "cell_size": {"x": cell, "y": cell},
        "row_stride": nx * 4 * len(GRID_FIELDS), "cell_stride": 4 * len(GRID_FIELDS),
        "fields": [{"name": k, "offset": 4 * i, "type": FLOAT32} for i, k in enumerate(GRID_FIELDS)],
        "data": base64.b64encode(data.tobytes()).decode(),
    }


def append_to_session(recording: Path, m: MarginMap, png: Path, centre_m: tuple[float, float] | None) -> int:
    """Rewrite the session MCAP with the map messages added (atomic replace); returns how many
    messages the file holds afterwards."""
    from mcap.records import Channel, Message, Metadata, Schema

    records, _ = read_records(recording)
    tmp = recording.with_name(recording.name + ".map-tmp")
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, str, dict[str, Any]]] = {}
    last_ns = 0
    out = McapLog(tmp)
    try:
        for rec in records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                sc = schemas.get(rec.schema_id)
                channels[rec.id] = (rec.topic, sc.name if sc else "", json.loads(sc.data) if sc and sc.data else {})
            elif isinstance(rec, Message) and rec.channel_id in channels:
                topic, name, schema = channels[rec.channel_id]
                if topic.startswith("/map/"):
                    continue  # an earlier map of this session: replaced
                out.write(topic, name, schema, rec.data, log_time_ns=rec.log_time, publish_time_ns=rec.publish_time)
                last_ns = max(last_ns, rec.log_time)
            elif isinstance(rec, Metadata):
                out.add_metadata(rec.name, dict(rec.metadata))
        stamp = last_ns + 1
        ts = {"sec": stamp // 10**9, "nsec": stamp % 10**9}
        if centre_m is not None:
            out.write("/map/grid", "foxglove.Grid", GRID_SCHEMA, json.dumps(grid_message(m, centre_m, stamp)).encode(),
                      log_time_ns=stamp)
        out.write("/map/boundary", "foxglove.GeoJSON", GEOJSON_SCHEMA,
                  json.dumps({"geojson": json.dumps(m.geojson())}).encode(), log_time_ns=stamp)
        out.write("/map/image", "foxglove.CompressedImage", IMAGE_SCHEMA, json.dumps(
            {"timestamp": ts, "frame_id": "scene", "format": "png",
             "data": base64.b64encode(png.read_bytes()).decode()}).encode(), log_time_ns=stamp)
        count = out.count
    finally:
        out.close()
    os.replace(tmp, recording)
    return count


def write_map_outputs(m: MarginMap, out_dir: Path, scene_rgb: np.ndarray | None, title: str = "",
                      truth_mm: np.ndarray | None = None, region_mm: np.ndarray | None = None) -> dict[str, Path]:
    """``map.png``, ``map.npz``, ``boundary.geojson`` in ``out_dir`` (the evaluation adds the
    true boundary and the region, dashed, to the figure)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"figure": out_dir / "map.png", "data": out_dir / "map.npz", "boundary": out_dir / "boundary.geojson"}
    plot_map(m, scene_rgb, paths["figure"], title, truth_mm, region_mm)
    save_npz(m, paths["data"])
    paths["boundary"].write_text(json.dumps(m.geojson()) + "\n")
    return paths


DEFAULT_MODEL = "models/tissue/classifier.npz"


def map_session(recording: str | Path, out_dir: str | Path, *, model_path: str | Path = DEFAULT_MODEL,
                cfg: Any = None, write_mcap: bool = True) -> tuple[MarginMap, dict[str, Path]]:
    """The margin map of a session recording: figures and data in ``out_dir``, and (``write_mcap``)
    the map written into the recording. Camera and cell description: ``deploy/spectro.yaml``."""
    from common.config import load_config
    from services.spectro.classifier import TissueClassifier
    from services.spectro.config import SpectroConfig
    from services.spectro.registration import Registrar

    from . import launch
    from .margin_map import MapConfig, SpectraTable, build_map
    from .session import decode_jpeg_rgb, load_session

    recording = Path(recording)
    session = load_session(recording)
    cfg = cfg or MapConfig()
    table = SpectraTable.from_bodies(session.topic("drs/spectro/spectrum"), cfg.stages, cfg.line_ids)
    reg = Registrar(load_config(SpectroConfig, launch.DEPLOY / "spectro.yaml").registration)
    spec = reg.cfg.samples.get(table.sample_frame)
    centre = (spec[0], spec[1]) if spec else None
    m = build_map(table, TissueClassifier.load(model_path), cfg, reg.camera, centre)
    scene = decode_jpeg_rgb(session.first_scene_jpeg) if session.first_scene_jpeg is not None else None
    paths = write_map_outputs(m, Path(out_dir), scene, title=f"({table.sample_frame})")
    if write_mcap:
        append_to_session(recording, m, paths["figure"], centre)
        paths["mcap"] = recording
    return m, paths
