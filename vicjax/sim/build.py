"""Programmatic MJCF generation for the Sawyer-like arm and the gear-set scenes.

The shipped files in ``mjcf/`` are written by this module (``python -m vicjax.sim.build``
regenerates them; a test checks that the committed files match). Hand-writing a ring of
boxes is error-prone, so the geometry lives here, as functions the other tasks reuse:

- :func:`arm_xml` — the 7-DOF Sawyer-like arm (URDF joint offsets/rotations, masses,
  limits, armature, damping, friction loss), the wrist F/T sensor body, the gripper and a
  ``held`` body that carries the held part's collision geoms (rigidly welded: no joint).
- :func:`ring_of_boxes` — a bore (hole) or an outer ring as ``n`` boxes around an axis.
- :func:`spoke_peg` — a round peg from capsules: the shank and a flat tip of horizontal
  capsule spokes (chamfer-free, or with a small edge break).
- :func:`scene_xml` — ``<mujoco>`` wrapper with the physics options and explicit
  contact ``<pair>``s (every geom has ``contype = conaffinity = 0``; only listed pairs
  collide, so the collision cost is exactly the listed pairs).

All lengths are metres. The arm's base sits at the world origin; the work surface (the
top of the table) is the plane ``z = TABLE_Z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

# --------------------------------------------------------------------------------------
# The arm. Offsets parent->child joint frame (m) and URDF rpy (rad) of the Rethink Sawyer.
# --------------------------------------------------------------------------------------
JOINT_NAMES = tuple(f"j{i}" for i in range(7))
_PI = math.pi
# (pos, rpy) of joint i's frame in its parent link's frame (URDF right_j0..right_j6).
_JOINT_FRAMES = (
    ((0.0, 0.0, 0.08), (0.0, 0.0, 0.0)),
    ((0.081, 0.05, 0.237), (-_PI / 2, _PI / 2, 0.0)),
    ((0.0, -0.14, 0.1425), (_PI / 2, 0.0, 0.0)),
    ((0.0, -0.042, 0.26), (-_PI / 2, 0.0, 0.0)),
    ((0.0, -0.125, -0.1265), (_PI / 2, 0.0, 0.0)),
    ((0.0, 0.031, 0.275), (-_PI / 2, 0.0, 0.0)),
    ((0.0, -0.11, 0.1053), (-_PI / 2, -0.17453, _PI)),  # the 10 degree wrist tilt
)
FLANGE_OFFSET = 0.0245  # flange (right_hand) beyond j6 along j6's axis
JOINT_RANGE = (
    (-3.0503, 3.0503),
    (-3.8095, 2.2736),
    (-3.0426, 3.0426),
    (-3.0439, 3.0439),
    (-2.9761, 2.9761),
    (-2.9761, 2.9761),
    (-4.7124, 4.7124),
)
TORQUE_LIMIT = (80.0, 80.0, 40.0, 40.0, 9.0, 9.0, 9.0)
VELOCITY_LIMIT = (1.74, 1.328, 1.957, 1.957, 3.485, 3.485, 4.545)
# Link masses (kg) of the Sawyer URDF (right_l0..right_l6); base 2.07 + head 1.58 are static.
LINK_MASS = (5.3213, 4.505, 1.745, 2.5097, 1.1136, 1.5625, 0.3292)
LINK_RADIUS = (0.065, 0.06, 0.05, 0.05, 0.045, 0.045, 0.035)
ARMATURE = (1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5)
DAMPING = 0.1
FRICTIONLOSS = (0.3, 0.3, 0.2, 0.2, 0.1, 0.1, 0.1)

# Tool stack below the flange, along the flange z axis (m, kg).
FT_LENGTH, FT_MASS, FT_RADIUS = 0.03, 0.15, 0.04  # wrist F/T sensor body
PALM_LENGTH, GRIPPER_MASS = 0.05, 0.6  # gripper palm
FINGER_LENGTH = 0.05  # fingers below the palm

TABLE_Z = 0.0  # the work surface


def rpy_quat(rpy) -> np.ndarray:
    """URDF rpy (extrinsic x-y-z) -> MuJoCo quaternion (w, x, y, z)."""
    x, y, z, w = Rotation.from_euler("xyz", rpy).as_quat()
    return np.array([w, x, y, z])


def fmt(v) -> str:
    """Numbers as an MJCF attribute value: ``v`` (scalar or sequence) space-separated, 9 significant digits."""
    return " ".join(f"{float(a):.9g}" for a in np.atleast_1d(v))


@dataclass
class HeldPart:
    """The part held in the gripper.

    Attributes:
      geoms: MJCF ``<geom>`` lines placed in the ``held`` body (origin = the part's tip
        centre, z axis pointing away from the gripper, i.e. down in the nominal pose).
      grip_length: length of the part from its tip to the gripper's fingertip plane (m).
      mass: the part's mass (kg), given to a massless-geom inertial.
      sites: extra ``<site>`` lines in the ``held`` body.
    """

    geoms: list[str]
    grip_length: float
    mass: float
    sites: list[str] = field(default_factory=list)


def arm_xml(part: HeldPart) -> str:
    """The arm's ``<body>`` tree (child of worldbody) holding ``part``.

    Bodies: ``base``, ``l0``..``l6``, ``flange``, ``ft_sensor`` (site ``ft``, the F/T
    sensor frame: origin on the flange face, z along the tool axis away from the arm),
    ``gripper`` (site ``tcp``: the nominal tip of the held part, same orientation as
    ``ft``), ``held`` (the part, welded to the gripper; the per-trial grasp offset moves
    this body). Arm geoms are visual only (``contype = conaffinity = 0``, group 1).
    """
    lines = ['<body name="base" pos="0 0 0">',
             '  <geom name="base_vis" type="cylinder" size="0.09 0.04" pos="0 0 0.04" group="1" '
             'contype="0" conaffinity="0" mass="2.07" rgba=".5 .1 .1 1"/>']
    depth = 1
    for i in range(7):
        pos, rpy = _JOINT_FRAMES[i]
        nxt = _JOINT_FRAMES[i + 1][0] if i < 6 else (0.0, 0.0, FLANGE_OFFSET)
        ind = "  " * depth
        lines.append(f'{ind}<body name="l{i}" pos="{fmt(pos)}" quat="{fmt(rpy_quat(rpy))}" gravcomp="1">')
        lines.append(
            f'{ind}  <joint name="{JOINT_NAMES[i]}" axis="0 0 1" range="{fmt(JOINT_RANGE[i])}" '
            f'armature="{ARMATURE[i]}" damping="{DAMPING}" frictionloss="{FRICTIONLOSS[i]}" '
            f'actuatorfrcrange="{-TORQUE_LIMIT[i]} {TORQUE_LIMIT[i]}" actuatorgravcomp="true"/>'
        )
        lines.append(
            f'{ind}  <geom name="l{i}_vis" type="capsule" fromto="0 0 0 {fmt(nxt)}" size="{LINK_RADIUS[i]}" '
            f'mass="{LINK_MASS[i]}" group="1" contype="0" conaffinity="0" rgba=".6 .1 .1 1"/>'
        )
        depth += 1
    ind = "  " * depth
    lines += [
        f'{ind}<body name="flange" pos="0 0 {FLANGE_OFFSET}" quat="{fmt(rpy_quat((0, 0, _PI / 2)))}" gravcomp="1">',
        f'{ind}  <body name="ft_sensor" pos="0 0 0" gravcomp="1">',
        f'{ind}    <site name="ft" pos="0 0 0" size="0.01" group="3"/>',
        f'{ind}    <geom name="ft_vis" type="cylinder" size="{FT_RADIUS} {FT_LENGTH / 2}" pos="0 0 {FT_LENGTH / 2}" '
        f'mass="{FT_MASS}" group="1" contype="0" conaffinity="0" rgba=".2 .2 .2 1"/>',
        f'{ind}    <body name="gripper" pos="0 0 {FT_LENGTH}" gravcomp="1">',
        f'{ind}      <geom name="palm_vis" type="box" size="0.04 0.025 {PALM_LENGTH / 2}" pos="0 0 {PALM_LENGTH / 2}" '
        f'mass="{GRIPPER_MASS * 0.8}" group="1" contype="0" conaffinity="0" rgba=".3 .3 .3 1"/>',
        f'{ind}      <geom name="finger_l_vis" type="box" size="0.006 0.01 {FINGER_LENGTH / 2}" '
        f'pos="0.02 0 {PALM_LENGTH + FINGER_LENGTH / 2}" mass="{GRIPPER_MASS * 0.1}" group="1" '
        f'contype="0" conaffinity="0" rgba=".3 .3 .3 1"/>',
        f'{ind}      <geom name="finger_r_vis" type="box" size="0.006 0.01 {FINGER_LENGTH / 2}" '
        f'pos="-0.02 0 {PALM_LENGTH + FINGER_LENGTH / 2}" mass="{GRIPPER_MASS * 0.1}" group="1" '
        f'contype="0" conaffinity="0" rgba=".3 .3 .3 1"/>',
        f'{ind}      <site name="tcp" pos="0 0 {PALM_LENGTH + FINGER_LENGTH + part.grip_length}" size="0.004" group="3"/>',
        f'{ind}      <body name="held" pos="0 0 {PALM_LENGTH + FINGER_LENGTH + part.grip_length}" gravcomp="1">',
        f'{ind}        <inertial pos="0 0 {-part.grip_length / 2}" mass="{part.mass}" '
        f'diaginertia="{fmt([part.mass * part.grip_length**2 / 12] * 2 + [part.mass * 1e-5])}"/>',
        f'{ind}        <site name="part_tip" pos="0 0 0" size="0.003" group="3"/>',
    ]
    lines += [f"{ind}        {g}" for g in part.geoms + part.sites]
    lines += [f"{ind}      </body>", f"{ind}    </body>", f"{ind}  </body>", f"{ind}</body>"]
    for d in range(depth - 1, -1, -1):
        lines.append("  " * d + "</body>")
    return "\n".join(lines)


def spoke_peg(radius: float, length: float, n_spokes: int = 3, spoke_radius: float = 0.0002,
              prefix: str = "peg", edge_break: float = 0.0, **attrs) -> list[str]:
    """A round peg of ``radius`` and ``length`` with a flat tip, capsules only.

    The body origin is the tip centre; the peg extends along -z (towards the gripper).
    Geoms: ``{prefix}_spoke0..`` — ``n_spokes`` horizontal capsules of radius
    ``spoke_radius`` through the axis (ends every ``180 / n_spokes`` degrees, reaching
    ``radius - edge_break``), their undersides forming the flat tip face at z = 0;
    ``{prefix}_shank`` — a capsule of ``radius`` whose lower hemisphere ends on the tip
    plane. With ``edge_break = 0``, resting on a rim, the spoke ends catch it whenever the
    peg is more than about 0.12 mm (3 spokes, 10 mm peg, 0.1 mm radial clearance) off the
    bore axis, so the shank's round end never acts as a chamfer; only the spokes' end caps
    round the tip's edge (by ``spoke_radius``). With ``edge_break > 0`` the face stops that far short of
    ``radius`` and the shank's round end becomes a broken edge (a lead-in ``edge_break``
    wide radially). Capsule-box pairs are ~5x cheaper in MJX than box-box.
    """
    rho = spoke_radius
    half = radius - edge_break - rho
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    out = []
    for i in range(n_spokes):
        a = math.pi * i / n_spokes
        c, s = half * math.cos(a), half * math.sin(a)
        out.append(f'<geom name="{prefix}_spoke{i}" type="capsule" fromto="{-c:.9g} {-s:.9g} {-rho:.9g} '
                   f'{c:.9g} {s:.9g} {-rho:.9g}" size="{rho:.9g}" {extra}/>')
    out.append(f'<geom name="{prefix}_shank" type="capsule" fromto="0 0 {-radius:.9g} 0 0 {-length:.9g}" '
               f'size="{radius:.9g}" {extra}/>')
    return out


def octagon_peg(radius: float, length: float, tip_height: float | None = None, prefix: str = "peg",
                **attrs) -> list[str]:
    """A round peg with a flat regular-octagon tip (boxes) and a capsule shank.

    The body origin is the tip centre; the peg extends along -z. Geoms
    ``{prefix}_tip0..3``: four boxes ``w x w tan(22.5 deg)`` (``w = radius cos(22.5 deg)``)
    rotated 0/45/90/135 degrees about the axis, whose union is exactly the regular octagon
    of circumradius ``radius``, from the tip to ``tip_height`` (default ``radius``);
    ``{prefix}_shank``: a capsule of ``radius`` with its lower hemisphere buried in the
    octagon prism (two ``w x w`` squares would make an 8-pointed star reaching 1.31
    radius). Box-box pairs are ~5x costlier in MJX than
    capsule-box: prefer :func:`spoke_peg` where it does the job.
    """
    h = radius if tip_height is None else tip_height
    w = radius * math.cos(math.pi / 8)  # octagon apothem
    s = w * math.tan(math.pi / 8)  # half side
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    out = [
        f'<geom name="{prefix}_tip{i}" type="box" size="{w:.9g} {s:.9g} {h / 2:.9g}" pos="0 0 {-h / 2:.9g}" '
        f'quat="{fmt(rpy_quat((0, 0, i * math.pi / 4)))}" {extra}/>'
        for i in range(4)
    ]
    out.append(f'<geom name="{prefix}_shank" type="capsule" fromto="0 0 {-radius:.9g} 0 0 {-length:.9g}" '
               f'size="{radius:.9g}" {extra}/>')
    return out


def ring_of_boxes(prefix: str, apothem: float, thickness: float, z0: float, z1: float, n: int = 12,
                  phase: float = 0.0, **attrs) -> list[str]:
    """``n`` boxes around the z axis forming a regular ``n``-gon bore.

    The inner faces are at distance ``apothem`` from the axis (the bore's inscribed
    radius: a round peg of radius r has radial clearance ``apothem - r`` against every
    face), each box is ``thickness`` thick radially and spans ``z0..z1``. Boxes are long
    enough tangentially to overlap at the corners, so there is no gap in the wall.
    """
    half_t = thickness / 2
    rc = apothem + half_t
    half_len = (apothem + thickness) * math.tan(math.pi / n) + 1e-4
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    out = []
    for i in range(n):
        a = phase + 2 * math.pi * i / n
        out.append(
            f'<geom name="{prefix}{i}" type="box" size="{half_t:.9g} {half_len:.9g} {(z1 - z0) / 2:.9g}" '
            f'pos="{rc * math.cos(a):.9g} {rc * math.sin(a):.9g} {(z0 + z1) / 2:.9g}" '
            f'quat="{fmt(rpy_quat((0, 0, a)))}" {extra}/>'
        )
    return out


def scene_xml(model_name: str, part: HeldPart, world: list[str], pairs: list[tuple[str, str]], *,
              timestep: float, contact: dict, extra_option: str = "", iterations: int = 6,
              ls_iterations: int = 8, max_contact_points: int | None = None) -> str:
    """Wrap arm, work pieces and explicit contact pairs into a complete ``<mujoco>`` model.

    ``iterations`` / ``ls_iterations``: Newton solver and line-search iterations.
    ``max_contact_points``: MJX custom numeric: each step only the ``max_contact_points``
    most-penetrating contacts (of all the pairs' contact slots) get constraint rows (MJX
    takes a top-k on the contact distance); exact while no more contacts than that
    penetrate at once (contacts at positive distance carry no force). ``None``: all slots.
    """
    custom = ("" if max_contact_points is None else
              f'  <custom><numeric name="max_contact_points" data="{int(max_contact_points)}"/></custom>\n')
    pair_lines = [
        f'<pair geom1="{a}" geom2="{b}" condim="3" friction="{fmt(contact["friction"])}" '
        f'solref="{fmt(contact["solref"])}" solimp="{fmt(contact["solimp"])}"/>'
        for a, b in pairs
    ]
    act = "\n".join(
        f'    <motor name="m{i}" joint="j{i}" gear="1" ctrllimited="true" ctrlrange="{-t} {t}"/>'
        for i, t in enumerate(TORQUE_LIMIT)
    )
    world_s = "\n".join("    " + w for w in world)
    arm = "\n".join("    " + a for a in arm_xml(part).splitlines())
    return f"""<!-- Generated by vicjax.sim.build ({model_name}); do not edit by hand: run
     `python -m vicjax.sim.build` to regenerate. Dimensions: mjcf/README.md. -->
<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
{custom}  <option timestep="{timestep}" integrator="implicitfast" solver="Newton" iterations="{iterations}"
          ls_iterations="{ls_iterations}" cone="pyramidal" {extra_option}>
    <flag warmstart="enable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="0.5 0 2" dir="0 0 -1"/>
    <geom name="table_vis" type="box" size="0.5 0.5 0.01" pos="0.6 0 {TABLE_Z - 0.01}" group="1" rgba=".8 .8 .75 1"/>
{world_s}
{arm}
  </worldbody>
  <contact>
{chr(10).join("    " + p for p in pair_lines)}
  </contact>
  <actuator>
{act}
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
"""


# --------------------------------------------------------------------------------------
# Task 1: peg in hole.
# --------------------------------------------------------------------------------------
PEG = dict(
    radius=0.005,  # peg diameter 10 mm
    clearance=0.0002,  # diametral clearance 0.2 mm -> bore apothem 5.1 mm
    length=0.06,  # peg length from tip to fingertips
    mass=0.03,
    hole_depth=0.02,
    boss_thickness=0.01,  # radial wall thickness of the bore ring
    n_boxes=12,
    n_spokes=3,
    spoke_radius=0.0002,
    # the tip face stops 0.25 mm short of the peg's radius: a machinist's edge break
    # (the shank's round end is the broken edge). It widens the capture window of a
    # straight-down insertion from ~0.12 mm to ~0.5 mm (1 mm off still jams: mjcf/README.md).
    edge_break=0.00025,
    plate_size=(0.08, 0.08, 0.005),  # half sizes of the base plate box
    plate_pos=(0.55, 0.16, TABLE_Z + 0.005),  # nominal base plate centre (world)
    timestep=0.002,
    friction=(0.3, 0.3, 0.005),
    solref=(0.004, 1.0),
    solimp=(0.95, 0.99, 0.0005, 0.5, 2.0),
    # Newton solver iterations / line-search iterations (3 / 4 is faster in MJX but lets an
    # impact penetrate 1.3 mm, against 0.2 mm at 6 / 8: mjcf/README.md), and MJX speed:
    # constraint rows for only the 32 most-penetrating of the 102 contact slots (at most 10
    # penetrate at once in the scripted rollouts: exact).
    iterations=6,
    ls_iterations=8,
    max_contact_points=32,
)


def peg_xml(p: dict = PEG) -> str:
    """Task 1 ``peg``: a 10 mm round peg into a 12-box bore standing on a base plate.

    (The bore is a boss: 12 boxes standing on the plate, so the peg's tip meets the
    boss's top face when off the hole and the plate's top face at the bottom of the hole.)

    Body ``plate`` (static, pose = the task parameter) holds the base plate box
    ``plate_top`` (its top face is the hole's bottom) and the bore ring ``bore0..`` from
    the plate top up by ``hole_depth``. Sites ``goal`` (the bore's entrance centre, z up
    along the bore axis) and ``hole_bottom``.
    """
    r = p["radius"]
    apothem = r + p["clearance"] / 2
    hx, hy, hz = p["plate_size"]
    depth = p["hole_depth"]
    peg_col = dict(rgba=".8 .7 .2 1")
    part = HeldPart(
        geoms=spoke_peg(r, p["length"], n_spokes=p["n_spokes"], spoke_radius=p["spoke_radius"],
                        edge_break=p.get("edge_break", 0.0), **peg_col),
        grip_length=p["length"],
        mass=p["mass"],
    )
    world = [
        f'<body name="plate" pos="{fmt(p["plate_pos"])}">',
        f'  <geom name="plate_top" type="box" size="{hx} {hy} {hz}" rgba=".4 .4 .5 1"/>',
        *["  " + g for g in ring_of_boxes("bore", apothem, p["boss_thickness"], hz, hz + depth,
                                          n=p["n_boxes"], rgba=".5 .5 .6 1")],
        f'  <site name="goal" pos="0 0 {hz + depth}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    bore = [f"bore{i}" for i in range(p["n_boxes"])]
    spokes = [f"peg_spoke{i}" for i in range(p["n_spokes"])]
    # The tip (spokes) meets the bore's rim, walls and bottom; the shank only the walls.
    pairs = [(a, b) for a in spokes for b in ["plate_top"] + bore] + [("peg_shank", b) for b in bore]
    contact = dict(friction=p["friction"], solref=p["solref"], solimp=p["solimp"])
    return scene_xml("vicjax_peg", part, world, pairs, timestep=p["timestep"], contact=contact,
                     iterations=p["iterations"], ls_iterations=p["ls_iterations"],
                     max_contact_points=p["max_contact_points"])


SCENES = {"peg": peg_xml}


def mjcf_dir() -> Path:
    """The repository's ``mjcf/`` folder (for regeneration from a checkout)."""
    return Path(__file__).resolve().parents[2] / "mjcf"


def write_all(folder: Path | None = None) -> list[Path]:
    """Write every scene of :data:`SCENES` as ``<folder>/<name>.xml``; returns the paths."""
    folder = mjcf_dir() if folder is None else Path(folder)
    out = []
    for name, fn in SCENES.items():
        path = folder / f"{name}.xml"
        path.write_text(fn())
        out.append(path)
    return out


if __name__ == "__main__":  # pragma: no cover
    for path in write_all():
        print("wrote", path)
