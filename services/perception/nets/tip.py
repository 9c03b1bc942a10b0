"""Single-class probe-tip detector in the spirit of YOLO-v5 (Jocher et al., Ultralytics).

Backbone: 3×3 stride-2 stem, then strided convolutions each followed by a C3 (CSP bottleneck)
stage, SPPF at stride 16. Neck: one top-down path (upsample, concatenate, C3) down to the head
stride (8, or 4 for a finer grid). Head: a 1×1 convolution predicting, for every grid cell,

- objectness logit (is the tip point in or next to this cell),
- point offset ``(sigmoid·2 − 0.5)`` in cells from the cell's corner (YOLO-v5's xy parametrisation,
  range −0.5…1.5, so the two nearest neighbour cells can be responsible too): the sub-pixel tip,
- ``log`` of the distances from the point to the box's left, top, right, bottom edges, in cells.

One object per image: decoding takes the most confident cell and averages the points of the
confident cells around it (weights = objectness), which refines the point below one cell.
Coordinates are pixels of the network input, ``(x, y)`` = (u right, v down).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import ConvBnAct, scaled

N_OUT = 7  # objectness, point (2), box distances (4)


def _conv(cin: int, cout: int, k: int = 1, s: int = 1) -> ConvBnAct:
    return ConvBnAct(cin, cout, k, s, act="silu")


class YoloBottleneck(nn.Module):
    """1×1 then 3×3 conv with an optional residual add (YOLO-v5 ``Bottleneck``)."""

    def __init__(self, c: int, shortcut: bool = True) -> None:
        super().__init__()
        self.cv1 = _conv(c, c, 1)
        self.cv2 = _conv(c, c, 3)
        self.add = shortcut

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3(nn.Module):
    """CSP stage: half the channels go through ``n`` bottlenecks, half bypass, then fuse."""

    def __init__(self, cin: int, cout: int, n: int = 1, shortcut: bool = True) -> None:
        super().__init__()
        c_ = max(2, cout // 2)
        self.cv1 = _conv(cin, c_)
        self.cv2 = _conv(cin, c_)
        self.m = nn.Sequential(*[YoloBottleneck(c_, shortcut) for _ in range(n)])
        self.cv3 = _conv(2 * c_, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cv3(torch.cat([self.m(self.cv1(x)), self.cv2(x)], dim=1))


class SPPF(nn.Module):
    """Spatial pyramid pooling (fast): three chained 5×5 max-pools, concatenated."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        c_ = max(2, cin // 2)
        self.cv1 = _conv(cin, c_)
        self.cv2 = _conv(4 * c_, cout)
        self.pool = nn.MaxPool2d(5, 1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.cv1(x)
        y1 = self.pool(x)
        y2 = self.pool(y1)
        return self.cv2(torch.cat([x, y1, y2, self.pool(y2)], dim=1))


class TipDetector(nn.Module):
    """(N, 3, H, W) image in [0, 1] → (N, 7, H/s, W/s) raw head output (s = ``head_stride``).

    ``width_mult`` scales channels (1.0 = YOLO-v5l widths 64…512), ``depth_mult`` the number of
    bottlenecks per C3 stage (1.0 = 3/6/9).
    """

    def __init__(
        self, *, width_mult: float = 1.0, depth_mult: float = 1.0, head_stride: int = 8, in_ch: int = 3
    ) -> None:
        super().__init__()
        if head_stride not in (4, 8):
            raise ValueError("head_stride must be 4 or 8")
        self.head_stride = head_stride
        c0, c1, c2, c3 = (scaled(c, width_mult) for c in (64, 128, 256, 512))
        d1, d2, d3 = (max(1, round(n * depth_mult)) for n in (3, 6, 9))
        self.stem = _conv(in_ch, c0, 3, 2)  # /2
        self.p2 = nn.Sequential(_conv(c0, c1, 3, 2), C3(c1, c1, d1))  # /4
        self.p3 = nn.Sequential(_conv(c1, c2, 3, 2), C3(c2, c2, d2))  # /8
        self.p4 = nn.Sequential(_conv(c2, c3, 3, 2), C3(c3, c3, d3), SPPF(c3, c3))  # /16
        self.lat4 = _conv(c3, c2)
        self.td3 = C3(2 * c2, c2, d1, shortcut=False)
        if head_stride == 4:
            self.lat3 = _conv(c2, c1)
            self.td2 = C3(2 * c1, c1, d1, shortcut=False)
            head_ch = c1
        else:
            head_ch = c2
        self.head = nn.Conv2d(head_ch, N_OUT, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f2 = self.p2(self.stem(x))
        f3 = self.p3(f2)
        f4 = self.p4(f3)
        y = self.td3(torch.cat([F.interpolate(self.lat4(f4), size=f3.shape[-2:]), f3], dim=1))
        if self.head_stride == 4:
            y = self.td2(torch.cat([F.interpolate(self.lat3(y), size=f2.shape[-2:]), f2], dim=1))
        return self.head(y)


@dataclass
class TipDetection:
    """Decoded detection in network-input pixels: confidence, tip point (x, y), box (x1, y1, x2, y2)."""

    conf: float
    point: tuple[float, float]
    box: tuple[float, float, float, float]


def _grid(h: int, w: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    gy, gx = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return gx.float(), gy.float()


def decode_dense(out: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-cell objectness (N, H, W), points (N, 2, H, W) and box edges (N, 4, H, W), in pixels."""
    _, _, h, w = out.shape
    gx, gy = _grid(h, w, out.device)
    obj = torch.sigmoid(out[:, 0])
    off = torch.sigmoid(out[:, 1:3]) * 2.0 - 0.5
    px = (gx + off[:, 0]) * stride
    py = (gy + off[:, 1]) * stride
    dist = torch.exp(out[:, 3:7].clamp(-8.0, 8.0)) * stride
    box = torch.stack([px - dist[:, 0], py - dist[:, 1], px + dist[:, 2], py + dist[:, 3]], dim=1)
    return obj, torch.stack([px, py], dim=1), box


def decode(out: torch.Tensor, stride: int, radius: int = 1) -> list[TipDetection]:
    """The best detection of each image: the most confident cell, refined by the objectness-
    weighted mean of the points predicted by the cells within ``radius`` of it."""
    obj, pts, box = decode_dense(out, stride)
    n, h, w = obj.shape
    results = []
    for i in range(n):
        k = int(torch.argmax(obj[i]))
        cy, cx = divmod(k, w)
        ys = slice(max(0, cy - radius), min(h, cy + radius + 1))
        xs = slice(max(0, cx - radius), min(w, cx + radius + 1))
        wts = obj[i, ys, xs]
        wts = wts * (wts >= 0.5 * obj[i, cy, cx])
        total = wts.sum().clamp_min(1e-9)
        point = ((pts[i, :, ys, xs] * wts).sum(dim=(1, 2)) / total).tolist()
        results.append(TipDetection(float(obj[i, cy, cx]), (point[0], point[1]), tuple(box[i, :, cy, cx].tolist())))  # type: ignore[arg-type]
    return results


def build_targets(
    points: torch.Tensor, boxes: torch.Tensor, present: torch.Tensor, shape: tuple[int, int], stride: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training targets (YOLO-v5 assignment: the cell holding the point and its two nearest
    neighbours). Returns objectness (N, H, W), positive mask (N, H, W), point-offset target
    (N, 2, H, W) in cells and log box-distance target (N, 4, H, W).

    ``points`` (N, 2) and ``boxes`` (N, 4, as x1 y1 x2 y2) are in input pixels; ``present`` (N,)
    is 1 where the tip is in the image.
    """
    n = points.shape[0]
    h, w = shape
    obj = torch.zeros(n, h, w)
    off = torch.zeros(n, 2, h, w)
    ltrb = torch.zeros(n, 4, h, w)
    g = points / stride
    dist = torch.stack(
        [
            points[:, 0] - boxes[:, 0],
            points[:, 1] - boxes[:, 1],
            boxes[:, 2] - points[:, 0],
            boxes[:, 3] - points[:, 1],
        ],
        dim=1,
    )
    logd = torch.log(dist.clamp_min(0.5) / stride)
    for i in range(n):
        if present[i] < 0.5:
            continue
        gx, gy = float(g[i, 0]), float(g[i, 1])
        cx, cy = int(gx), int(gy)
        fx, fy = gx - cx, gy - cy
        cells = [(cx, cy), (cx - 1 if fx < 0.5 else cx + 1, cy), (cx, cy - 1 if fy < 0.5 else cy + 1)]
        for x, y in cells:
            if 0 <= x < w and 0 <= y < h:
                obj[i, y, x] = 1.0
                off[i, 0, y, x] = gx - x
                off[i, 1, y, x] = gy - y
                ltrb[i, :, y, x] = logd[i]
    return obj, obj > 0.5, off, ltrb


def detector_loss(
    out: torch.Tensor,
    points: torch.Tensor,
    boxes: torch.Tensor,
    present: torch.Tensor,
    stride: int,
    *,
    obj_pos_weight: float = 1.0,
    point_weight: float = 5.0,
    box_weight: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Objectness BCE (mean over negative cells + ``obj_pos_weight`` × mean over positive cells)
    + L1 on the point offset and log box distances of the positive cells. Returns the total
    and its parts (for logging)."""
    grid_hw = (out.shape[-2], out.shape[-1])
    obj_t, pos, off_t, ltrb_t = build_targets(points.cpu(), boxes.cpu(), present.cpu(), grid_hw, stride)
    obj_t, pos, off_t, ltrb_t = (t.to(out.device) for t in (obj_t, pos, off_t, ltrb_t))
    bce = F.binary_cross_entropy_with_logits(out[:, 0], obj_t, reduction="none")
    neg = ~pos
    l_obj = bce[neg].mean() if neg.any() else bce.sum() * 0.0
    if pos.any():  # positives and negatives weighted as classes, not by count (3 vs ~1000 cells)
        l_obj = l_obj + obj_pos_weight * bce[pos].mean()
    if pos.any():
        off_p = torch.sigmoid(out[:, 1:3]) * 2.0 - 0.5
        mask2 = pos.unsqueeze(1).expand_as(off_p)
        l_pt = F.l1_loss(off_p[mask2], off_t[mask2])
        mask4 = pos.unsqueeze(1).expand_as(ltrb_t)
        l_box = F.l1_loss(out[:, 3:7][mask4], ltrb_t[mask4])
    else:
        l_pt = l_box = out.sum() * 0.0
    total = l_obj + point_weight * l_pt + box_weight * l_box
    return total, {"obj": float(l_obj.detach()), "point": float(l_pt.detach()), "box": float(l_box.detach())}
