"""Render the twin's documentation frames into a folder (``docs/img`` by default).

Run: ``python -m services.robot_io.sim.figures [OUT_DIR]``. Writes ``twin_scene.png`` (probe
in contact on the rump steak), ``twin_scene_<sample>.png`` (one per sample, tip at the contact
plane), ``twin_wrist_h<h>.png`` for h = -5, 0, 10, 40 mm on the rump steak (the seed's data
collection sample, upscaled x2 for viewing), ``twin_wrist_sweep.png`` (-10 ... 40 mm) and
``twin_labels.png`` (scene crop with the light mask and tip box drawn on it).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from . import MujocoTwin, TwinConfig

SWEEP_MM = (-10.0, -7.5, -5.0, -2.5, 0.0, 2.5, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0)


def _tip_at(twin: MujocoTwin, sample_id: str, height_mm: float, dx_m: float = 0.008, dy_m: float = -0.006) -> None:
    cx, cy = twin.samples[sample_id].centre_xy_m
    x, y = cx + dx_m, cy + dy_m
    twin.place_tip(np.array([x, y, twin.surface_z_m(x, y) + height_mm / 1000.0]))


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def _wrist_big(grey: np.ndarray) -> np.ndarray:
    return cv2.resize(grey, (grey.shape[1] * 2, grey.shape[0] * 2), interpolation=cv2.INTER_NEAREST)


def _labelled_crop(twin: MujocoTwin) -> np.ndarray:
    image = twin.cameras["scene"].grab().copy()
    labels = twin.scene_labels()
    truth = twin.truth()
    image[labels.light_mask] = (0.5 * image[labels.light_mask] + [0, 127, 0]).astype(np.uint8)
    if labels.tip_box_px is not None:
        u0, v0, u1, v1 = (int(round(b)) for b in labels.tip_box_px)
        cv2.rectangle(image, (u0, v0), (u1, v1), (0, 255, 255), 1)
    for (u, v), colour in ((truth.tip_px, (0, 0, 255)), (truth.light_px, (255, 0, 255))):
        cv2.drawMarker(image, (int(round(u)), int(round(v))), colour, cv2.MARKER_CROSS, 9, 1)
    u, v = (int(round(c)) for c in truth.tip_px)
    crop = image[max(0, v - 60):v + 60, max(0, u - 80):u + 80]
    return cv2.resize(crop, (crop.shape[1] * 3, crop.shape[0] * 3), interpolation=cv2.INTER_NEAREST)


def render_all(out_dir: Path) -> list[Path]:
    """Render every documentation frame into ``out_dir``; returns the paths written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with MujocoTwin(TwinConfig()) as twin:
        _tip_at(twin, "rump_steak", -2.0)
        written.append(out_dir / "twin_scene.png")
        _write_rgb(written[-1], twin.cameras["scene"].grab())
        for sid in twin.sample_ids:
            _tip_at(twin, sid, 0.0)
            written.append(out_dir / f"twin_scene_{sid}.png")
            _write_rgb(written[-1], twin.cameras["scene"].grab())
        sweep = []
        for h in SWEEP_MM:
            _tip_at(twin, "rump_steak", h)
            grey = twin.cameras["wrist"].grab()
            sweep.append(cv2.putText(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), f"{h:+.1f} mm", (4, 14),
                                     cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 200, 255), 1))
            if h in (-5.0, 0.0, 10.0, 40.0):
                written.append(out_dir / f"twin_wrist_h{int(h)}.png")
                cv2.imwrite(str(written[-1]), _wrist_big(grey))
        written.append(out_dir / "twin_wrist_sweep.png")
        cv2.imwrite(str(written[-1]), np.vstack([np.hstack(sweep[:6]), np.hstack(sweep[6:])]))
        _tip_at(twin, "lamb_liver", 6.0)
        written.append(out_dir / "twin_labels.png")
        _write_rgb(written[-1], _labelled_crop(twin))
    return written


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: ``python -m services.robot_io.sim.figures [OUT_DIR]``."""
    args = sys.argv[1:] if argv is None else argv
    for path in render_all(Path(args[0] if args else "docs/img")):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
