"""MJCF of the DRS scanning cell, generated from a :class:`TwinConfig` (no model files).

Read top to bottom: options and visuals, assets (one height field, texture and material per
sample), then the world: table, robot (KUKA LBR iiwa 14 R820 from primitive capsules and
cylinders, kinematics from REFERENCE.md), the DRS probe and wrist camera on the flange, the
platform with four spring-mounted samples, the light-spot decal and the scene camera.

Height-field elevations and texture pixels are filled in after compilation
(:func:`fill_procedural_data`), so the XML stays short. Collision: only the probe tip's sphere
(``contype=1``) collides, with the samples and the platform (``conaffinity=1``); the arm and
the rest of the probe are visual only.

Geom groups: 0 arm and probe, 1 tissue, platform and table,
2 light decal, 3 the hidden tip collider.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from .config import TwinConfig
from .surfaces import HFIELD_N, TEXTURE_N, height_field, texture_rgb

JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
JOINT_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
JOINT_VELOCITY_LIMITS_DEG_S = (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0)
# Joint-axis offsets along the chain (REFERENCE.md): base->J1, J1->J2, ..., J6->J7, J7->flange.
LINK_OFFSETS_M = (0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081, 0.045)
JOINT_AXES = ("0 0 1", "0 1 0", "0 0 1", "0 -1 0", "0 0 1", "0 1 0", "0 0 1")
LINK_MASSES_KG = (4.0, 4.0, 3.0, 2.7, 1.7, 1.8, 0.3)
LINK_RADII_M = (0.075, 0.072, 0.068, 0.066, 0.062, 0.058, 0.045)

PLATFORM_HALF_M = 0.115
"""Half the edge of the square platform the samples lie on (m)."""
GROUP_ARM, GROUP_SURFACE, GROUP_DECAL, GROUP_COLLIDER = 0, 1, 2, 3
HALO_RINGS = 8
"""Number of halo rings in the light decal (plus one core disc and one dimple disc)."""
DECAL_GEOMS = ("light_dimple", *(f"light_halo{j}" for j in range(HALO_RINGS, 0, -1)), "light_core")
"""Decal geoms from the bottom (largest, drawn first) to the top (the core)."""


@dataclass(frozen=True)
class SampleGeometry:
    """Where a sample's block sits (world, m) and how large its surface is."""

    sample_id: str
    centre_xy_m: tuple[float, float]
    half_size_m: float
    base_z_m: float
    """Height of the lowest point of the rest surface (platform top + block thickness)."""
    relief_m: float


def sample_geometry(cfg: TwinConfig) -> dict[str, SampleGeometry]:
    """Footprint and heights of every sample, keyed by sample id."""
    px, py, pz = cfg.platform_centre_m
    return {
        sid: SampleGeometry(sid, (px + s.offset_xy_m[0], py + s.offset_xy_m[1]), s.size_m / 2,
                            pz + s.thickness_m, s.relief_m)
        for sid, s in cfg.samples.items()
    }


def _v(values: ArrayLike) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(values))


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` (camera looks along -z)."""
    forward = target - pos
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return _v(np.concatenate([x, y]))


def _header(cfg: TwinConfig) -> str:
    lc = cfg.lighting
    return f"""
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.physics_dt_s}" integrator="implicitfast" cone="pyramidal"/>
  <statistic extent="1.5" center="0.4 0 0.4"/>
  <visual>
    <global offwidth="{max(cfg.scene_camera.width_px, cfg.wrist_camera.width_px)}"
            offheight="{max(cfg.scene_camera.height_px, cfg.wrist_camera.height_px)}"/>
    <quality offsamples="4" numslices="16" numstacks="8" numquads="2"/>
    <map znear="0.004" zfar="4"/>
    <headlight ambient="{_v([lc.headlight_ambient] * 3)}" diffuse="{_v([lc.headlight_diffuse] * 3)}"
               specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" group="{GROUP_ARM}"/>
    <default class="contact">
      <geom solref="{cfg.contact_timeconst_s} 1" solimp="0.95 0.99 0.0005" condim="3"
            friction="{cfg.probe.tip_friction} 0.005 0.0001"/>
    </default>
    <default class="decal">
      <geom type="cylinder" group="{GROUP_DECAL}" material="decal" mass="0"/>
    </default>
  </default>"""


def _assets(cfg: TwinConfig) -> str:
    parts = ["""
  <asset>
    <texture name="table_tex" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.42 0.42 0.44" rgb2="0.38 0.38 0.40"/>
    <material name="table" texture="table_tex" texrepeat="6 6" specular="0.1"/>
    <material name="platform" rgba="0.86 0.88 0.90 1" specular="0.2" shininess="0.2"/>
    <material name="arm_grey" rgba="0.82 0.82 0.80 1" specular="0.4" shininess="0.5"/>
    <material name="arm_dark" rgba="0.25 0.25 0.27 1" specular="0.3" shininess="0.4"/>
    <material name="kuka_orange" rgba="0.95 0.45 0.05 1" specular="0.3"/>
    <material name="steel" rgba="0.72 0.74 0.76 1" specular="0.9" shininess="0.9"/>
    <material name="holder" rgba="0.12 0.30 0.65 1" specular="0.2" shininess="0.2"/>
    <material name="camera_black" rgba="0.05 0.05 0.05 1" specular="0.5"/>
    <material name="decal" emission="1" specular="0" shininess="0.5"/>"""]
    for sid, s in cfg.samples.items():
        parts.append(f"""
    <hfield name="{sid}_hf" nrow="{HFIELD_N}" ncol="{HFIELD_N}"
            size="{_v([s.size_m / 2, s.size_m / 2, s.relief_m, s.thickness_m])}"/>
    <texture name="{sid}_tex" type="2d" builtin="flat" width="{TEXTURE_N}" height="{TEXTURE_N}"
             rgb1="1 1 1"/>
    <material name="{sid}_mat" texture="{sid}_tex" texrepeat="1 1" specular="{s.specular}"
              shininess="{s.shininess}"/>""")
    parts.append("\n  </asset>")
    return "".join(parts)


def _capsule(z0: float, z1: float, radius: float, material: str = "arm_grey") -> str:
    return f'<geom type="capsule" fromto="0 0 {z0:.5g} 0 0 {z1:.5g}" size="{radius}" material="{material}"/>'


def _joint_housing(z: float, axis: str, radius: float) -> str:
    """A cylinder across the joint axis (the drive housing), dark grey."""
    ax = np.array([float(a) for a in axis.split()])
    half = 0.8 * radius
    a, b = np.array([0, 0, z]) - ax * half, np.array([0, 0, z]) + ax * half
    return (f'<geom type="cylinder" fromto="{_v(a)} {_v(b)}" size="{radius * 1.02:.4g}" '
            f'material="arm_dark"/>')


def _arm(cfg: TwinConfig) -> tuple[str, str]:
    """The iiwa chain as nested bodies; returns (opening XML, closing tags). Frames are aligned
    with the world at q = 0 (the DH zero pose: straight up)."""
    opened = [f"""
    <body name="base" pos="0 0 0">
      <geom type="cylinder" fromto="0 0 0 0 0 {LINK_OFFSETS_M[0] - 0.01}" size="0.11" material="arm_grey"/>
      <geom type="cylinder" fromto="0 0 0 0 0 0.02" size="0.125" material="kuka_orange"/>"""]
    indent = "      "
    for i in range(7):
        offset = LINK_OFFSETS_M[i]
        length = LINK_OFFSETS_M[i + 1]
        radius = LINK_RADII_M[i]
        mass = LINK_MASSES_KG[i]
        inertia = mass * radius**2 / 2
        lim = np.deg2rad(JOINT_LIMITS_DEG[i])
        next_axis = JOINT_AXES[i + 1] if i < 6 else None
        geoms = [_capsule(0.0, length * 0.8, radius)]
        if next_axis is not None and next_axis != "0 0 1":
            geoms.append(_joint_housing(length, next_axis, radius * 0.95))
        else:
            geoms.append(_capsule(length * 0.8, length, radius * 0.9, "arm_dark"))
        if i == 6:
            geoms = [f'<geom type="cylinder" fromto="0 0 0 0 0 {length}" size="{radius}" material="arm_dark"/>']
        body = f"""
{indent}<body name="link{i + 1}" pos="0 0 {offset}" gravcomp="1">
{indent}  <inertial pos="0 0 {length / 2:.4g}" mass="{mass}" diaginertia="{_v([inertia * 2, inertia * 2, inertia])}"/>
{indent}  <joint name="{JOINT_NAMES[i]}" axis="{JOINT_AXES[i]}" range="{-lim:.6f} {lim:.6f}"/>
{indent}  """ + f"\n{indent}  ".join(geoms)
        opened.append(body)
        indent += "  "
    opened.append(_probe(cfg, indent))
    closing = "".join(f"\n{'      ' + '  ' * (k - 1)}</body>" for k in range(7, 0, -1)) + "\n    </body>"
    return "".join(opened), closing


def _probe(cfg: TwinConfig, indent: str) -> str:
    """Holder, steel tube, tip site, tip collider and the wrist camera, in the flange frame
    (z out of the flange: the probe axis)."""
    p, w = cfg.probe, cfg.wrist_camera
    r = p.tube_diameter_m / 2
    z_hold = p.holder_length_m
    z_tip = z_hold + p.tube_length_m
    z_end = z_tip - p.tip_end_length_m
    cam = np.array([w.offset_m, 0.0, z_hold * 0.6])
    aim = np.array([0.0, 0.0, z_tip + w.aim_beyond_tip_m])
    view = (aim - cam) / np.linalg.norm(aim - cam)
    cam_box = cam - view * 0.0085
    return f"""
{indent}<body name="tool" pos="0 0 {LINK_OFFSETS_M[7]}" gravcomp="1">
{indent}  <inertial pos="0 0 0.04" mass="0.35" diaginertia="0.001 0.001 0.0004"/>
{indent}  <geom name="holder" type="cylinder" fromto="0 0 0 0 0 {z_hold}" size="0.032" material="holder"/>
{indent}  <geom name="camera_arm" type="box" pos="{w.offset_m / 2 + 0.01} 0 {z_hold * 0.6}"
{indent}        size="{w.offset_m / 2} 0.010 0.006" material="holder"/>
{indent}  <geom name="wrist_camera_body" type="box" pos="{_v(cam_box)}" size="0.007 0.007 0.007"
{indent}        material="camera_black"/>
{indent}  <geom name="probe_tube" type="cylinder" fromto="0 0 {z_hold} 0 0 {z_end}" size="{r}" material="steel"/>
{indent}  <geom name="probe_tip_end" type="cylinder" fromto="0 0 {z_end} 0 0 {z_tip}" size="{r}"
{indent}        material="steel"/>
{indent}  <geom name="tip_collider" class="contact" type="sphere" pos="0 0 {z_tip - r}" size="{r}"
{indent}        contype="1" group="{GROUP_COLLIDER}" rgba="1 0 0 0.5"/>
{indent}  <site name="probe_tip" pos="0 0 {z_tip}" size="0.001"/>
{indent}  <camera name="wrist" pos="{_v(cam)}" xyaxes="{_look_at_xyaxes(cam, aim, np.array([0.0, 0.0, -1.0]))}"
{indent}          fovy="{w.fovy_deg}"/>
{indent}</body>"""


def _platform_and_samples(cfg: TwinConfig) -> str:
    px, py, pz = cfg.platform_centre_m
    parts = [f"""
    <geom name="platform" class="contact" type="box" pos="{px} {py} {pz - 0.025}"
          size="{PLATFORM_HALF_M} {PLATFORM_HALF_M} 0.025"
          material="platform" group="{GROUP_SURFACE}" conaffinity="1"/>"""]
    for sid, g in sample_geometry(cfg).items():
        s = cfg.samples[sid]
        damping = 2.0 * s.damping_ratio * np.sqrt(s.stiffness_n_m * s.mass_kg)
        inertia = s.mass_kg * s.size_m**2 / 6
        parts.append(f"""
    <body name="sample_{sid}" pos="{g.centre_xy_m[0]} {g.centre_xy_m[1]} {pz}" gravcomp="1">
      <inertial pos="0 0 {s.thickness_m / 2}" mass="{s.mass_kg}" diaginertia="{_v([inertia] * 3)}"/>
      <joint name="{sid}_slide" type="slide" axis="0 0 1" stiffness="{s.stiffness_n_m}"
             damping="{damping:.4g}" range="-0.03 0.01"/>
      <geom name="{sid}_surface" class="contact" type="hfield" hfield="{sid}_hf" pos="0 0 {s.thickness_m}"
            material="{sid}_mat" group="{GROUP_SURFACE}" conaffinity="1"/>
    </body>""")
    return "".join(parts)


def _decal() -> str:
    """The light spot: a mocap body (z = surface normal) carrying concentric thin discs; their
    radii, lifts and colours are set every frame by :mod:`services.robot_io.sim.light`."""
    # Distinct non-zero positions, so MuJoCo does not mark the discs as sharing the body frame
    # (``geom_sameframe``), which would make it ignore the lifts written into ``geom_pos``.
    geoms = "".join(f'\n      <geom name="{name}" class="decal" pos="0 0 {1e-4 * (k + 1):.4g}" size="0.003 0.00004"'
                    f' rgba="1 1 1 0"/>' for k, name in enumerate(DECAL_GEOMS))
    return f"""
    <body name="light_decal" mocap="true" pos="0.6 0 0.08">{geoms}
    </body>"""


def _world(cfg: TwinConfig) -> str:
    sc, lc = cfg.scene_camera, cfg.lighting
    arm_open, arm_close = _arm(cfg)
    key = np.asarray(lc.key_pos_m)
    key_dir = np.asarray(cfg.platform_centre_m) - key
    key_dir /= np.linalg.norm(key_dir)
    cam_xy = _look_at_xyaxes(np.asarray(sc.pos_m, float), np.asarray(sc.target_m, float), np.array([0.0, 0.0, 1.0]))
    return f"""
  <worldbody>
    <light name="key" pos="{_v(key)}" dir="{_v(key_dir)}" directional="false" castshadow="false"
           diffuse="{_v([lc.key_diffuse] * 3)}" ambient="{_v([lc.key_ambient] * 3)}"
           specular="{_v([lc.key_specular] * 3)}" attenuation="1 0 0" cutoff="60" exponent="1"/>
    <geom name="table" type="plane" size="1.5 1.5 0.1" material="table" group="{GROUP_SURFACE}"/>{arm_open}{arm_close}
{_platform_and_samples(cfg)}{_decal()}
    <camera name="scene" pos="{_v(sc.pos_m)}" xyaxes="{cam_xy}" fovy="{sc.fovy_deg}"/>
  </worldbody>"""


def build_mjcf(cfg: TwinConfig) -> str:
    """The complete MJCF text of the cell for ``cfg``."""
    return f'<mujoco model="drs_cell">{_header(cfg)}{_assets(cfg)}{_world(cfg)}\n</mujoco>\n'


def fill_procedural_data(model: mujoco.MjModel, cfg: TwinConfig) -> None:
    """Write every sample's height field and texture (seeded by ``cfg.seed``) into ``model``."""
    for index, (sid, spec) in enumerate(cfg.samples.items()):
        hf = model.hfield(f"{sid}_hf")
        start = int(model.hfield_adr[hf.id])
        model.hfield_data[start:start + HFIELD_N * HFIELD_N] = height_field(spec, cfg.seed, index).ravel()
        write_texture(model, f"{sid}_tex", texture_rgb(spec, cfg.seed, index))


def write_texture(model: mujoco.MjModel, name: str, rgb: np.ndarray) -> None:
    """Copy an RGB uint8 image into texture ``name`` of ``model`` (same size as declared)."""
    tex = model.texture(name)
    adr, h, w = int(model.tex_adr[tex.id]), int(model.tex_height[tex.id]), int(model.tex_width[tex.id])
    nchannel = int(model.tex_nchannel[tex.id])
    view = model.tex_data[adr:adr + h * w * nchannel].reshape(h, w, nchannel)
    view[..., :3] = rgb
    if nchannel == 4:
        view[..., 3] = 255
