"""The YOLO-style head: target assignment, decoding and the loss."""

from __future__ import annotations

import numpy as np
import torch

from services.perception.nets.tip import TipDetector, build_targets, decode, detector_loss


def _raw_for_point(x: float, y: float, stride: int, shape: tuple[int, int]) -> torch.Tensor:
    """A head output whose only confident cell encodes point (x, y)."""
    h, w = shape
    out = torch.full((1, 7, h, w), -10.0)
    cx, cy = int(x / stride), int(y / stride)
    out[0, 0, cy, cx] = 10.0
    for ch, frac in ((1, x / stride - cx), (2, y / stride - cy)):
        p = (frac + 0.5) / 2.0  # inverse of sigmoid(.)*2-0.5
        out[0, ch, cy, cx] = torch.logit(torch.tensor(p))
    out[0, 3:7, cy, cx] = 0.0  # box edges one cell from the point
    return out


def test_decode_recovers_a_sub_pixel_point_and_box() -> None:
    out = _raw_for_point(37.3, 21.8, 4, (30, 40))
    det = decode(out, 4)[0]
    assert det.conf > 0.99
    assert abs(det.point[0] - 37.3) < 1e-3 and abs(det.point[1] - 21.8) < 1e-3
    assert abs(det.box[0] - (37.3 - 4)) < 1e-3 and abs(det.box[3] - (21.8 + 4)) < 1e-3


def test_targets_assign_the_cell_and_its_two_nearest_neighbours() -> None:
    pts = torch.tensor([[10.0, 13.0]])  # cell (2, 3) at stride 4, fractions 0.5, 0.25
    boxes = torch.tensor([[6.0, 0.0, 14.0, 13.0]])
    obj, pos, off, _ = build_targets(pts, boxes, torch.ones(1), (8, 8), 4)
    cells = {(int(y), int(x)) for y, x in torch.nonzero(pos[0])}
    assert cells == {(3, 2), (3, 3), (2, 2)}
    assert abs(float(off[0, 0, 3, 3]) - (2.5 - 3)) < 1e-6  # neighbour offset in -0.5..1.5


def test_absent_tip_has_no_positive_cell() -> None:
    obj, pos, _, _ = build_targets(torch.tensor([[10.0, 10.0]]), torch.zeros(1, 4), torch.zeros(1), (8, 8), 4)
    assert not pos.any() and float(obj.sum()) == 0.0


def test_detector_loss_falls_when_fitting_one_batch() -> None:
    torch.manual_seed(0)
    net = TipDetector(width_mult=0.125, depth_mult=0.33, head_stride=4)
    x = torch.rand(4, 3, 32, 32)
    pts = torch.tensor([[20.0, 30.0], [10.0, 12.0], [23.0, 5.0], [10.0, 10.0]])
    boxes = torch.cat([pts - 5, pts + 5], dim=1)
    opt = torch.optim.Adam(net.parameters(), 5e-3)
    losses = []
    for _ in range(30):
        loss, parts = detector_loss(net(x), pts, boxes, torch.ones(4), 4)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert set(parts) == {"obj", "point", "box"}
    assert np.mean(losses[-3:]) < 0.4 * losses[0]


def test_the_pipelines_numpy_decode_equals_the_torch_decode() -> None:
    from services.perception.pipeline import decode_tip

    g = torch.Generator().manual_seed(3)
    for k in range(20):
        out = torch.randn((1, 7, 30, 40), generator=g) * 3.0
        if k % 2:  # a confident cell with confident neighbours, so the weighted mean matters
            out[0, 0, 10:13, 20:23] = 6.0 + torch.rand((3, 3), generator=g)
        if k == 4:  # the best cell on the border: a clipped neighbourhood
            out[0, 0, 0, 39] = 20.0
        want = decode(out, 4)[0]
        got = decode_tip(out.numpy(), 4)
        assert abs(got.conf - want.conf) < 1e-6
        assert np.allclose(got.point, want.point, atol=1e-4)
        assert np.allclose(got.box, want.box, atol=1e-3)
