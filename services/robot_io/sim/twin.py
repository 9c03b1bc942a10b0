"""The MuJoCo digital twin of the DRS scanning cell (robot_io's ``sim`` backend).

:class:`MujocoTwin` implements :class:`services.robot_io.arm.Twin` (and so ``Arm``):

- the arm is a stiff position-controlled iiwa: every physics step the commanded joint
  velocity (clipped to the velocity limits) is integrated into the joint positions, so the tip
  follows ``J dq`` exactly; contact forces do not deflect it (like the real arm, whose joint
  servos hold position);
- tissue samples are blocks on vertical springs: a probe pushing with force F indents them by
  F/k; only the tip collides;
- the light spot is a decal placed where the probe axis meets the rest surface (found on the
  height fields' own triangles, :class:`~services.robot_io.sim.surfaces.SurfaceMap`);
- frames are rendered in worker threads from snapshots (:mod:`services.robot_io.sim.render`),
  with the tissue drawn at rest: pressed in, the tube sinks into the surface and the decal shows
  the pressure (narrower, brighter halo, dimple ring).

Frames: world = robot base (x forward, y left, z up), metres. The tip frame's z axis points out
of the probe (world -z when pointing straight down). Scene pixels: u right, v down, pixel
centres at integer coordinates (the top-left pixel's centre is (0, 0)).

Robot clock = simulation time, counted in whole control periods (``time_ns``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from common.config import from_dict
from common.errors import ConfigError, SimulationError, ValidationError

from ..arm import JointLimits, TruthSnapshot
from . import mjcf
from .config import TwinConfig
from .ik import IkSolver
from .light import DecalLayout, decal_layout
from .render import RenderSnapshot, RenderWorker, SimCamera, VisualParams
from .surfaces import SurfaceMap, SurfacePatch

log = logging.getLogger(__name__)

DOWN_ROT = np.diag([-1.0, 1.0, -1.0])
"""Tip rotation pointing straight down (columns: tip x = world -x, y = world y, z = world -z),
the flange orientation of the home pose."""
_SETTLE_WITHIN_M = 0.001
"""A teleported tip this close above a sample (or below it) is settled in contact."""
_DECAL_LAYER_GAP_M = 6e-5
_DECAL_HALF_THICKNESS_M = 4e-5


@dataclass(frozen=True)
class LightSpot:
    """Where the light meets the rest surface and how the decal looks there."""

    centre_m: np.ndarray
    normal: np.ndarray
    height_mm: float
    """Signed distance from the tip to the hit point along the probe axis (negative: the tip
    is below the rest surface)."""
    layout: DecalLayout | None
    """None when the probe axis meets no surface within range."""


@dataclass(frozen=True)
class SceneLabels:
    """Perception labels from one segmentation render of the scene camera."""

    stamp_ns: int
    light_mask: np.ndarray
    """bool (H, W): the illuminated area as seen by the scene camera (occlusion included)."""
    tip_box_px: tuple[float, float, float, float] | None
    """(u0, v0, u1, v1) bounds of the visible tip end (last ``tip_end_length_m`` of the tube),
    in the pixel-centre convention (a single pixel i spans i - 0.5 .. i + 0.5); None if hidden."""
    light_whole_mask: np.ndarray | None = None
    """bool (H, W): the whole illuminated area, the part the arm and probe hide from the camera
    included (a second segmentation render without them); None unless asked for."""

    def whole_light_mask(self) -> np.ndarray:
        """:attr:`light_whole_mask`; raises ``SimulationError`` if the labels were rendered
        without ``whole_spot``."""
        if self.light_whole_mask is None:
            raise SimulationError("scene labels rendered without whole_spot=True")
        return self.light_whole_mask


def _on_sight_line(centre_m: np.ndarray, normal: np.ndarray, height_m: float, eye_m: np.ndarray) -> np.ndarray:
    """Origin for a decal whose discs float ``height_m`` along ``normal`` so that they lie on the
    line from ``eye_m`` to ``centre_m``: the origin moves within the decal's plane only."""
    ray = np.asarray(eye_m, float) - centre_m
    along = float(ray @ normal)
    if along <= 1e-9:  # the camera is level with or below the decal plane: leave it
        return centre_m
    return centre_m + ray * (height_m / along) - normal * height_m


def _geom_ids(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(object id, is-a-geom mask) of a segmentation image (H, W, 2)."""
    return seg[..., 0], seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)


def _lit_mask(seg: np.ndarray, lit_geom_ids: np.ndarray) -> np.ndarray:
    """bool (H, W): where a segmentation image shows one of the lit decal geoms."""
    objid, is_geom = _geom_ids(seg)
    return is_geom & np.isin(objid, lit_geom_ids)


class MujocoTwin:
    """The digital twin: arm, probe, light, two cameras and four tissue samples.

    Use as a context manager (or call :meth:`close`) so the render threads and their OpenGL
    contexts are released.
    """

    def __init__(self, cfg: TwinConfig | None = None) -> None:
        self.cfg = cfg or TwinConfig()
        self._check_config()
        self.model = _compile(self.cfg)
        self.data = mujoco.MjData(self.model)
        self._ids()
        self.limits = JointLimits(
            lower_rad=self.model.jnt_range[self._jnt_ids, 0].copy(),
            upper_rad=self.model.jnt_range[self._jnt_ids, 1].copy(),
            velocity_rad_s=np.deg2rad(mjcf.JOINT_VELOCITY_LIMITS_DEG_S),
        )
        self.sample_ids = tuple(self.cfg.samples)
        self.surface = SurfaceMap([self._patch(g) for g in mjcf.sample_geometry(self.cfg).values()],
                                  self.cfg.platform_centre_m, mjcf.PLATFORM_HALF_M)
        self.samples: dict[str, SurfacePatch] = self.surface.patches
        self._substeps = int(round(self.cfg.control_period_s / self.cfg.physics_dt_s))
        self._period_ns = int(round(self.cfg.control_period_s * 1e9))
        self._ik = IkSolver(self.model, self._tip_site, self._qpos_ids, self._dof_ids,
                            self.limits.lower_rad, self.limits.upper_rad)
        self._defaults = VisualParams.from_model(self.model, 0)
        self._visual = self._defaults
        self._glow_scale: dict[str, np.ndarray] = {}
        """Per-sample factors on the light-spot colour (set by :meth:`randomize`)."""
        self.home_q = self._solve_home()
        self._rng = np.random.default_rng(self.cfg.seed)
        self._q_cmd = self.home_q.copy()
        self._dq_cmd = np.zeros(7)
        self._dq = np.zeros(7)
        self._steps = 0
        self._spot_cache: tuple[int, LightSpot] | None = None
        threaded = self.cfg.render_threads
        sc, wc = self.cfg.scene_camera, self.cfg.wrist_camera
        self._workers = {
            "scene": RenderWorker(self.model, "scene", sc.width_px, sc.height_px,
                                  msaa_samples=sc.msaa_samples, threaded=threaded),
            "wrist": RenderWorker(self.model, "wrist", wc.width_px, wc.height_px, exposure=wc.exposure,
                                  msaa_samples=wc.msaa_samples, threaded=threaded),
        }
        self.cameras: dict[str, SimCamera] = {
            "scene": SimCamera("scene", self._workers["scene"], self.scene_snapshot),
            "wrist": SimCamera("wrist", self._workers["wrist"], self.snapshot, grey=True),
        }
        self.reset()

    # ------------------------------------------------------------------ set-up

    def _check_config(self) -> None:
        ratio = self.cfg.control_period_s / self.cfg.physics_dt_s
        if self.cfg.physics_dt_s > 0.002 or abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ConfigError("twin: physics_dt_s must be <= 2 ms and divide control_period_s")

    def _ids(self) -> None:
        m = self.model
        self._jnt_ids = np.array([m.joint(n).id for n in mjcf.JOINT_NAMES])
        self._qpos_ids = m.jnt_qposadr[self._jnt_ids].copy()
        self._dof_ids = m.jnt_dofadr[self._jnt_ids].copy()
        self._tip_site = m.site("probe_tip").id
        self._collider = m.geom("tip_collider").id
        self._tip_end_geom = m.geom("probe_tip_end").id
        self._scene_cam = m.camera("scene").id
        self._decal_body = m.body("light_decal").id
        self._decal_mocap = int(m.body_mocapid[self._decal_body])
        self._decal_geoms = np.array([m.geom(n).id for n in mjcf.DECAL_GEOMS])
        self._slide = {sid: (int(m.jnt_qposadr[m.joint(f"{sid}_slide").id]),
                             int(m.jnt_dofadr[m.joint(f"{sid}_slide").id])) for sid in self.cfg.samples}
        self._sample_mat = {sid: m.material(f"{sid}_mat").id for sid in self.cfg.samples}

    def _patch(self, g: mjcf.SampleGeometry) -> SurfacePatch:
        hf = self.model.hfield(f"{g.sample_id}_hf")
        n = int(hf.nrow[0])
        adr = int(self.model.hfield_adr[hf.id])
        field = self.model.hfield_data[adr:adr + n * n].reshape(n, n).copy()
        return SurfacePatch(g.sample_id, g.centre_xy_m, g.half_size_m, g.base_z_m, g.relief_m, field)

    def _solve_home(self) -> np.ndarray:
        target = np.asarray(self.cfg.platform_centre_m) + np.array([0.0, 0.0, self.cfg.home_height_m])
        seed = np.deg2rad(self.cfg.home_seed_q_deg)
        return self._ik.solve(target, DOWN_ROT, seed, seed)

    # ------------------------------------------------------------------ Arm

    @property
    def control_period_s(self) -> float:
        """Robot time advanced by one :meth:`step` (s)."""
        return self._period_ns / 1e9

    @property
    def probe_length_m(self) -> float:
        """Distance from the flange to the tip along the flange z axis (m)."""
        return self.cfg.probe.holder_length_m + self.cfg.probe.tube_length_m

    def time_ns(self) -> int:
        """Robot clock: simulation time in whole control periods (ns)."""
        return self._steps * self._period_ns

    def q(self) -> np.ndarray:
        """Joint positions (7,) rad."""
        return self.data.qpos[self._qpos_ids].copy()

    def dq(self) -> np.ndarray:
        """Joint velocities (7,) rad/s (the command as executed: clipped to the limits)."""
        return self._dq.copy()

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Probe-tip position (3,) m and rotation (3, 3) (columns = tip axes) in world."""
        return (self.data.site_xpos[self._tip_site].copy(),
                self.data.site_xmat[self._tip_site].reshape(3, 3).copy())

    def tip_jacobian(self) -> np.ndarray:
        """(6, 7) tip Jacobian (``mj_jacSite``): rows 0-2 linear (m/s per rad/s), 3-5 angular."""
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self._tip_site)
        return np.vstack([jacp[:, self._dof_ids], jacr[:, self._dof_ids]])

    def tip_velocity(self) -> np.ndarray:
        """Probe-tip linear velocity (3,) m/s in world."""
        return self.tip_jacobian()[:3] @ self._dq

    def command_joint_velocity(self, dq_rad_s: np.ndarray) -> None:
        """Joint velocity (7,) rad/s applied from the next :meth:`step` on (clipped to the
        velocity limits when executed). Raises :class:`ValidationError` on NaN or wrong shape."""
        dq = np.asarray(dq_rad_s, dtype=float)
        if dq.shape != (7,) or not np.all(np.isfinite(dq)):
            raise ValidationError(f"joint velocity command must be 7 finite numbers, got {dq_rad_s!r}")
        self._dq_cmd = dq.copy()

    def step(self) -> None:
        """Advance one control period: physics substeps with the arm following the command.

        Raises :class:`SimulationError` if MuJoCo reports a physics warning.
        """
        m, d, dt = self.model, self.data, self.cfg.physics_dt_s
        vlim = self.limits.velocity_rad_s
        dq = np.clip(self._dq_cmd, -vlim, vlim)
        for _ in range(self._substeps):
            d.qpos[self._qpos_ids] = self._q_cmd
            d.qvel[self._dof_ids] = dq
            mujoco.mj_step(m, d)
            q_next = self._q_cmd + dq * dt
            clipped = np.clip(q_next, self.limits.lower_rad, self.limits.upper_rad)
            at_limit = clipped != q_next
            if at_limit.any():
                log.debug("joint(s) %s stopped at their limits", (np.nonzero(at_limit)[0] + 1).tolist())
                dq = np.where(at_limit, 0.0, dq)
            self._q_cmd = clipped
        self._dq = dq
        self._hold_arm()
        self._steps += 1

    def _hold_arm(self) -> None:
        """Write the commanded arm state into the data and recompute everything derived."""
        self.data.qpos[self._qpos_ids] = self._q_cmd
        self.data.qvel[self._dof_ids] = self._dq
        mujoco.mj_forward(self.model, self.data)
        self._check_warnings()

    def _check_warnings(self) -> None:
        """Raise if MuJoCo counted any warning (the counters survive its automatic reset)."""
        counts = self.data.warning.number
        if counts.any():
            names = [mujoco.mjtWarning(i).name for i, c in enumerate(counts) if c]
            raise SimulationError(f"MuJoCo physics warning(s) {names} at t = {self.data.time:.4f} s")

    def external_force_n(self) -> float:
        """Contact force on the tip along world +z (pushing the probe up), N."""
        return float(self._tip_contact_forces()[1][2])

    def contact_force_n(self) -> float:
        """Normal contact force on the tip (sum over its contacts), N."""
        return float(self._tip_contact_forces()[0])

    def _tip_contact_forces(self) -> tuple[float, np.ndarray]:
        """(sum of normal forces, total world force on the probe) of the tip's contacts."""
        m, d = self.model, self.data
        normal, total, f6 = 0.0, np.zeros(3), np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            if con.exclude or self._collider not in (con.geom1, con.geom2):
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            frame = con.frame.reshape(3, 3)
            world = frame.T @ f6[:3]  # force of geom1 on geom2 along the normal geom1 -> geom2
            total += world if con.geom2 == self._collider else -world
            normal += f6[0]
        return normal, total

    # ------------------------------------------------------------------ Twin

    def reset(self, seed: int | None = None) -> None:
        """Home pose, tissue at rest, robot clock 0, default visuals; reseed the random
        generator (with ``seed``, else the configured seed)."""
        self._rng = np.random.default_rng(self.cfg.seed if seed is None else seed)
        mujoco.mj_resetData(self.model, self.data)
        self._apply_visual(self._defaults)
        self._glow_scale = {}
        self._spot_cache = None
        self._steps = 0
        self._teleport(self.home_q)

    def set_sample(self, sample_id: str) -> None:
        """Move the tip above the centre of ``sample_id`` (``above_sample_height_m``)."""
        if sample_id not in self.samples:
            raise ValidationError(f"unknown sample {sample_id!r}; known: {list(self.sample_ids)}")
        cx, cy = self.samples[sample_id].centre_xy_m
        self.place_tip(np.array([cx, cy, self.surface_z_m(cx, cy) + self.cfg.above_sample_height_m]))

    def place_tip(self, pos_m: np.ndarray, rot: np.ndarray | None = None) -> None:
        """Teleport the arm (IK) so the tip is at ``pos_m`` pointing straight down (or with tip
        rotation ``rot``, columns = tip axes in world), at rest.

        If the tip ends up below the rest surface, the sample is set to the matching
        indentation and left to settle in contact (robot clock unchanged). Raises
        :class:`SimulationError` if the pose is out of reach.
        """
        pos = np.asarray(pos_m, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValidationError(f"tip position must be 3 finite numbers, got {pos_m!r}")
        target_rot = DOWN_ROT if rot is None else np.asarray(rot, dtype=float)
        if target_rot.shape != (3, 3) or not np.allclose(target_rot @ target_rot.T, np.eye(3), atol=1e-6):
            raise ValidationError("tip rotation must be a 3x3 rotation matrix")
        q = self._ik.solve(pos, target_rot, self.q(), self.home_q)
        log.debug("teleport: tip to %s", np.round(pos, 4).tolist())
        self._teleport(q)

    def _teleport(self, q: np.ndarray) -> None:
        d = self.data
        self._q_cmd, self._dq, self._dq_cmd = q.copy(), np.zeros(7), np.zeros(7)
        for qadr, dadr in self._slide.values():
            d.qpos[qadr], d.qvel[dadr] = 0.0, 0.0
        d.qpos[self._qpos_ids] = q
        d.qvel[self._dof_ids] = 0.0
        mujoco.mj_kinematics(self.model, d)
        tip = d.site_xpos[self._tip_site]
        sid = self.sample_at(tip[0], tip[1])
        depth = self.surface_z_m(tip[0], tip[1]) - tip[2] if sid else -np.inf
        if depth > -_SETTLE_WITHIN_M:  # touching or nearly: let the contact settle
            d.qpos[self._slide[sid][0]] = -max(depth, 0.0)
            self._settle()
        self._hold_arm()
        self._spot_cache = None

    def _settle(self) -> None:
        """Run physics with the arm held until the tissue rests against the tip (time kept)."""
        d, t0 = self.data, self.data.time
        for _ in range(int(round(self.cfg.settle_time_s / self.cfg.physics_dt_s))):
            d.qpos[self._qpos_ids] = self._q_cmd
            d.qvel[self._dof_ids] = 0.0
            mujoco.mj_step(self.model, d)
        self._check_warnings()
        for _, dadr in self._slide.values():
            d.qvel[dadr] = 0.0
        d.time = t0

    def surface_z_m(self, x_m: float, y_m: float) -> float:
        """Rest height of the surface below (x, y) (tissue, platform or table), m; on a sample it
        is interpolated on the same triangles MuJoCo collides with."""
        return self.surface.height(x_m, y_m)

    def sample_at(self, x_m: float, y_m: float) -> str:
        """Id of the sample whose footprint contains (x, y), "" if none."""
        return self.surface.sample_at(x_m, y_m)

    def surface_xy_m(self) -> tuple[float, float]:
        """Tip (x, y) in the frame of the sample under it (origin at the sample centre, axes
        parallel to world), m; (nan, nan) if no sample is under the tip."""
        tip = self.tip_pose()[0]
        sid = self.sample_at(tip[0], tip[1])
        if not sid:
            return float("nan"), float("nan")
        cx, cy = self.samples[sid].centre_xy_m
        return float(tip[0] - cx), float(tip[1] - cy)

    def indentation_m(self, sample_id: str) -> float:
        """How far ``sample_id``'s block is pushed down from rest (m, >= 0 when pressed)."""
        return float(-self.data.qpos[self._slide[sample_id][0]])

    def stiffness_n_m(self, sample_id: str) -> float:
        """Spring constant of ``sample_id`` (N/m)."""
        return float(self.cfg.samples[sample_id].stiffness_n_m)

    def contact_height_mm(self) -> float:
        """(tip z - rest surface z below the tip) in mm: 0 at the standard contact plane."""
        tip = self.tip_pose()[0]
        return float((tip[2] - self.surface_z_m(tip[0], tip[1])) * 1000.0)

    def truth(self) -> TruthSnapshot:
        """Current simulation truth (positions in world m, pixels in the scene camera)."""
        tip = self.tip_pose()[0]
        spot = self.light_spot()
        light = spot.centre_m if spot.layout is not None else tip
        px = self.project_scene_px(np.vstack([tip, light]))
        force = self.contact_force_n()
        return TruthSnapshot(
            tip_px=(float(px[0, 0]), float(px[0, 1])),
            light_px=(float(px[1, 0]), float(px[1, 1])),
            tip_pos_m=(float(tip[0]), float(tip[1]), float(tip[2])),
            light_pos_m=(float(light[0]), float(light[1]), float(light[2])),
            contact_height_mm=self.contact_height_mm(),
            contact_force_n=force,
            in_contact=force > 1e-6,
            sample_id=self.sample_at(tip[0], tip[1]),
        )

    def project_scene_px(self, points_m: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) into the scene camera: (N, 2) pixels (u right, v down,
        pixel centres at integers). Points behind the camera give nan."""
        pts = np.atleast_2d(np.asarray(points_m, dtype=float))
        cam_pos = self.data.cam_xpos[self._scene_cam]
        cam_rot = self.data.cam_xmat[self._scene_cam].reshape(3, 3)
        local = (pts - cam_pos) @ cam_rot  # camera frame: x right, y up, looking along -z
        sc = self.cfg.scene_camera
        f = 0.5 * sc.height_px / np.tan(np.deg2rad(self.model.cam_fovy[self._scene_cam]) / 2)
        depth = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (sc.width_px - 1) / 2 + f * local[:, 0] / depth
            v = (sc.height_px - 1) / 2 - f * local[:, 1] / depth
        out = np.column_stack([u, v])
        out[depth <= 0] = np.nan
        return out

    # ------------------------------------------------------------------ light spot

    def light_spot(self) -> LightSpot:
        """The light spot for the current pose (cached per control step)."""
        if self._spot_cache is not None and self._spot_cache[0] == self._steps:
            return self._spot_cache[1]
        spot = self._compute_spot()
        self._spot_cache = (self._steps, spot)
        return spot

    def _compute_spot(self) -> LightSpot:
        tip, rot = self.tip_pose()
        axis = rot[:, 2]
        lc = self.cfg.light
        dist = self.surface.axis_hit(tip, axis)
        if dist is None or dist > lc.max_range_m:
            return LightSpot(tip.copy(), np.array([0.0, 0.0, 1.0]), float("inf"), None)
        centre = tip + axis * dist
        normal = self._surface_normal(centre[0], centre[1])
        sid = self.sample_at(centre[0], centre[1])
        glow = self.cfg.samples[sid].glow_rgb if sid else (1.0, 0.97, 0.92)
        if sid in self._glow_scale:
            r, g, b = (float(v) for v in np.clip(np.asarray(glow) * self._glow_scale[sid], 0.0, 1.0))
            glow = (r, g, b)
        height_mm = dist * 1000.0
        layout = decal_layout(height_mm, self.cfg.probe.tube_diameter_m / 2, glow, lc)
        return LightSpot(centre, normal, height_mm, layout)

    def _surface_normal(self, x: float, y: float, step: float = 0.0015) -> np.ndarray:
        dzdx = (self.surface_z_m(x + step, y) - self.surface_z_m(x - step, y)) / (2 * step)
        dzdy = (self.surface_z_m(x, y + step) - self.surface_z_m(x, y - step)) / (2 * step)
        n = np.array([-dzdx, -dzdy, 1.0])
        return n / np.linalg.norm(n)

    def _decal_lift(self, spot: LightSpot, radius_m: float) -> float:
        """How far the flat decal must float above the tangent plane so that the surface within
        ``radius_m`` does not poke through it (m)."""
        angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        rr = np.concatenate([np.full(16, radius_m), np.full(16, radius_m / 2)])
        aa = np.concatenate([angles, angles + np.pi / 16])
        px = spot.centre_m[0] + rr * np.cos(aa)
        py = spot.centre_m[1] + rr * np.sin(aa)
        z = self.surface.heights(px, py)
        n = spot.normal
        plane = spot.centre_m[2] - (n[0] * (px - spot.centre_m[0]) + n[1] * (py - spot.centre_m[1])) / n[2]
        return float(max(0.0, np.max(z - plane)))

    def _decal_arrays(self, sight_from_m: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(mocap pos, mocap quat, geom pos, geom size, geom rgba) of the decal now; with
        ``sight_from_m`` (a camera's world position) the decal slides in its plane so that its
        lit discs lie on the line of sight from there to the spot's centre."""
        spot = self.light_spot()
        n_geoms = len(self._decal_geoms)
        size = np.tile([1e-4, _DECAL_HALF_THICKNESS_M, 0.0], (n_geoms, 1))
        pos = np.zeros((n_geoms, 3))
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        if spot.layout is None:
            rgba = np.zeros((n_geoms, 4))
            return spot.centre_m, quat, pos, size, rgba
        layout = spot.layout
        # Float the decal so the surface does not poke through its bright, labelled part; the
        # faint outer halo may dip into a bump (lifting it clear too would float the whole spot
        # millimetres above strongly curved tissue, away from where the light meets it).
        lift = self._decal_lift(spot, float(np.max(layout.radii_m[layout.lit]))) + 1e-4
        pos[:, 2] = lift + _DECAL_LAYER_GAP_M * np.arange(n_geoms)
        size[:, 0] = np.maximum(layout.radii_m, 1e-5)
        mujoco.mju_quatZ2Vec(quat, spot.normal)
        origin = spot.centre_m
        if sight_from_m is not None:
            origin = _on_sight_line(spot.centre_m, spot.normal, float(pos[layout.lit, 2].mean()), sight_from_m)
        return origin, quat, pos, size, layout.rgba.copy()

    # ------------------------------------------------------------------ rendering and labels

    def snapshot(self, sight_from_m: np.ndarray | None = None) -> RenderSnapshot:
        """What the cameras would see now (tissue drawn at rest), for the render workers; with
        ``sight_from_m`` the decal is placed for a camera there (:meth:`_decal_arrays`)."""
        qpos = self.data.qpos.copy()
        for qadr, _ in self._slide.values():
            qpos[qadr] = 0.0
        mocap_pos = self.data.mocap_pos.copy()
        mocap_quat = self.data.mocap_quat.copy()
        centre, quat, gpos, gsize, grgba = self._decal_arrays(sight_from_m)
        mocap_pos[self._decal_mocap], mocap_quat[self._decal_mocap] = centre, quat
        layout = self.light_spot().layout
        lit = self._decal_geoms[layout.lit] if layout is not None else np.array([], dtype=int)
        return RenderSnapshot(self.time_ns(), qpos, mocap_pos, mocap_quat, self._decal_geoms.copy(),
                              gpos, gsize, grgba, lit, self._visual)

    def scene_snapshot(self) -> RenderSnapshot:
        """The snapshot the scene camera renders: the decal on its line of sight when
        ``light.scene_decal_on_sight_line`` (else :meth:`snapshot`)."""
        if not self.cfg.light.scene_decal_on_sight_line:
            return self.snapshot()
        return self.snapshot(self.data.cam_xpos[self._scene_cam].copy())

    def scene_labels(self, snapshot: RenderSnapshot | None = None, *, whole_spot: bool = False) -> SceneLabels:
        """Light mask and tip box from one segmentation render of the scene camera; with
        ``whole_spot`` also the light mask of a second render without the arm and probe."""
        snap = snapshot if snapshot is not None else self.scene_snapshot()
        camera = self.cameras["scene"]
        frame = camera.segment(snap)
        objid, is_geom = _geom_ids(frame.image)
        mask = _lit_mask(frame.image, snap.lit_geom_ids)
        tip = is_geom & (objid == self._tip_end_geom)
        box = None
        if tip.any():
            vs, us = np.nonzero(tip)
            box = (float(us.min()) - 0.5, float(vs.min()) - 0.5, float(us.max()) + 0.5, float(vs.max()) + 0.5)
        whole = None
        if whole_spot:
            whole = _lit_mask(camera.segment(snap, hidden_groups=(mjcf.GROUP_ARM,)).image, snap.lit_geom_ids)
        return SceneLabels(frame.stamp_ns, mask, box, whole)

    def scene_light_mask(self) -> np.ndarray:
        """bool (H, W): the illuminated area seen by the scene camera now."""
        return self.scene_labels().light_mask

    def tip_box_px(self) -> tuple[float, float, float, float] | None:
        """Bounding box (u0, v0, u1, v1) of the visible probe-tip end in the scene image now."""
        return self.scene_labels().tip_box_px

    # ------------------------------------------------------------------ randomisation

    def randomize(
        self,
        rng: np.random.Generator | None = None,
        *,
        albedo_range: tuple[float, float] | None = None,
        glow_range: tuple[float, float] | None = None,
    ) -> None:
        """Randomise lighting (intensity, direction), sample tint and texture scale and the
        scene camera pose (a few mm, tenths of a degree). For data sets also: ``albedo_range``
        (lo, hi) scales each sample's colour by one factor drawn in it (darker or lighter
        tissue than the twin's samples); ``glow_range`` scales the green and blue of each
        sample's light-spot colour by factors drawn in it (tissue that absorbs more or less of
        the probe's light: the spot's brightness no longer tells the tissue). :meth:`reset`
        restores defaults."""
        rng = rng if rng is not None else self._rng
        self._glow_scale = {}
        self._spot_cache = None
        m, lc, sc = self.model, self.cfg.lighting, self.cfg.scene_camera
        d0 = self._defaults
        gain = rng.uniform(*lc.intensity_range)
        m.light_diffuse[:] = d0.light_diffuse * gain
        m.light_specular[:] = d0.light_specular * gain
        m.light_ambient[:] = d0.light_ambient * rng.uniform(*lc.intensity_range)
        m.vis.headlight.diffuse[:] = d0.headlight_diffuse * rng.uniform(*lc.intensity_range)
        key_pos = d0.light_pos + rng.uniform(-lc.direction_jitter_m, lc.direction_jitter_m, d0.light_pos.shape)
        target = np.asarray(self.cfg.platform_centre_m)
        direction = target - key_pos
        m.light_pos[:] = key_pos
        m.light_dir[:] = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        for sid in self.sample_ids:
            mat = self._sample_mat[sid]
            m.mat_rgba[mat, :3] = d0.mat_rgba[mat, :3] * rng.uniform(1 - lc.tint_range, 1 + lc.tint_range, 3)
            if albedo_range is not None:
                m.mat_rgba[mat, :3] = np.clip(m.mat_rgba[mat, :3] * rng.uniform(*albedo_range), 0.0, 1.0)
            m.mat_texrepeat[mat, :] = rng.uniform(*lc.texture_scale_range)
            if glow_range is not None:
                self._glow_scale[sid] = np.array([1.0, *rng.uniform(*glow_range, 2)])
        cam = self._scene_cam
        m.cam_pos[cam] = d0.cam_pos[cam] + rng.uniform(-sc.jitter_pos_m, sc.jitter_pos_m, 3)
        jitter = np.zeros(4)
        axis = rng.normal(size=3)
        mujoco.mju_axisAngle2Quat(jitter, axis / np.linalg.norm(axis),
                                  np.deg2rad(rng.uniform(-1, 1) * sc.jitter_rot_deg))
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, d0.cam_quat[cam], jitter)
        m.cam_quat[cam] = quat
        self._publish_visual()

    def _apply_visual(self, vp: VisualParams) -> None:
        vp.apply_to(self.model)
        self._publish_visual()

    def _publish_visual(self) -> None:
        """New version of the visual parameters for the render workers; camera poses updated."""
        self._visual = VisualParams.from_model(self.model, self._visual.version + 1)
        mujoco.mj_camlight(self.model, self.data)

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Stop the render workers and free their OpenGL contexts."""
        for worker in self._workers.values():
            worker.close()

    def __enter__(self) -> MujocoTwin:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _compile(cfg: TwinConfig) -> mujoco.MjModel:
    """Compile the cell, failing on any MuJoCo warning; fill height fields and textures."""
    warnings: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(warnings.append)
    try:
        model = mujoco.MjModel.from_xml_string(mjcf.build_mjcf(cfg))
    except ValueError as exc:
        raise SimulationError(f"the twin's MJCF does not compile: {exc}") from exc
    finally:
        mujoco.set_mju_user_warning(previous)
    if warnings:
        raise SimulationError(f"MuJoCo warnings while compiling the twin: {warnings}")
    mjcf.fill_procedural_data(model, cfg)
    return model


def make_twin(**overrides: Any) -> MujocoTwin:
    """Factory for robot_io's backend table: a twin from a (nested) mapping of
    :class:`TwinConfig` fields, e.g. ``make_twin(seed=3, scene_camera={"fovy_deg": 30})``."""
    return MujocoTwin(from_dict(TwinConfig, overrides))
