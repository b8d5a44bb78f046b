"""Tasks 2-4 of the gear set: ``gear``, ``square`` and ``mesh`` (variations of ``peg``).

Every scene is the ``peg`` scene of :mod:`vicjax.sim.build` (same arm, gripper, F/T
sensor, base plate, physics options and contact settings, explicit contact ``<pair>``s
only) with another held part and other work pieces on the plate:

- :func:`gear_xml` — Task 2 ``gear``: the large gear (an 8-box bore, 12 mm nominal) onto a
  round, flat-topped 12 mm shaft; diametral clearance 0.08 mm (the tightest fit of the
  set, paper: "tighter than 0.1 mm").
- :func:`square_xml` — Task 3 ``square``: the small gear with an 8 mm square bore (four
  boxes) onto an 8 mm square shaft standing on a hinge with friction loss and damping:
  the shaft turns freely at contact, and stands 20 degrees off the gear's nominal
  orientation (plus, per trial, ``U(-45, 45)`` degrees: ``TaskSpec.work_angle_range_deg``),
  so the gear must be turned into line with the shaft's faces.
- :func:`mesh_xml` — Task 4 ``mesh``: a 20-tooth gear (an 8-box bore on a round 10 mm
  shaft, box teeth) going down next to an already mounted 20-tooth mating gear (on a
  hinge with friction), whose teeth must fall into the mating gear's gaps; the mating
  gear stands 0.4 tooth pitch out of mesh (plus, per trial, ``U(-9, 9)`` degrees, half a
  pitch each way: the tooth phase is unknown). Only tooth pairs that can touch within the
  search range are contact pairs (:func:`prune_tooth_pairs`).

All pieces are boxes and capsules (box-box and capsule-box: MJX-supported, no meshes).
Dimensions, clearances and the success criteria are documented in ``mjcf/README.md``.
``python -m vicjax.sim.gearset`` rewrites ``mjcf/{gear,square,mesh}.xml``.

The module also registers the three tasks (:data:`GEARSET_TASKS`) in the task registry
and defines, per task, the kinematics-only baseline's way-points (:data:`WAYPOINTS`,
:func:`waypoint_targets`, :func:`waypoint_policy`) and a scripted force-based strategy
(:func:`twist_search`): press lightly, turn the part about its axis through the search
range (square/mesh) or search in a spiral (gear), insert once it has dropped.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from vicjax.sim import build
from vicjax.sim.build import PEG, HeldPart, _f, _quat, ring_of_boxes, scene_xml
from vicjax.sim.tasks import PEG_LOOP_TASK_KP, PRELOAD_WRENCH, TaskSpec, register_task

# Tool orientation at the goal, in the goal frame (same as vicjax.sim.env.TOOL_IN_GOAL):
# tool x = goal y, tool y = goal x, tool z = -goal z. The held body has the tool's axes.
_TOOL_IN_GOAL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

_CONTACT = dict(friction=PEG["friction"], solref=PEG["solref"], solimp=PEG["solimp"])
_PLATE_HALF = PEG["plate_size"]
_PLATE_POS = PEG["plate_pos"]
_GEAR_RGBA = ".55 .3 .15 1"  # the brown gears of the Siemens set
_STEEL_RGBA = ".6 .6 .65 1"

# --------------------------------------------------------------------------------------
# Dimensions (m, kg). Documented in mjcf/README.md.
# --------------------------------------------------------------------------------------
GEAR = dict(
    shaft_radius=0.006,  # 12 mm shaft
    clearance=0.00008,  # diametral: bore apothem 6.04 mm
    shaft_height=0.02,  # above the plate top
    chamfer=0.0005,  # radial width of the shaft's lead-in
    thickness=0.01,  # gear (bore length)
    ring_thickness=0.004,  # radial wall of the bore boxes
    n_bore=8,
    outer_radius=0.03,  # visual
    grip_length=0.02,  # gear bottom to the fingertips (a 10 mm hub above the gear)
    mass=0.08,
)
SQUARE = dict(
    half_side=0.004,  # 8 mm square shaft
    clearance=0.0002,  # diametral (0.1 mm a side): socket half side 4.1 mm
    shaft_height=0.015,
    chamfer=0.0005,  # 45-degree chamfer on the shaft's top edges
    shaft_yaw_deg=20.0,  # the shaft's faces off the gear's nominal orientation
    angle_range_deg=45.0,  # per trial the shaft starts U(-45, 45) deg off that: any orientation (mod 90)
    shaft_mass=0.05,
    hinge_frictionloss=0.02,  # N m: holds against light contact friction, not heavy
    hinge_damping=0.002,  # N m s / rad
    hinge_armature=1e-4,  # kg m^2 (numerical stability of the light shaft)
    thickness=0.008,
    wall=0.004,
    outer_radius=0.018,  # visual
    grip_length=0.018,
    mass=0.04,
)
MESH = dict(
    shaft_radius=0.005,  # 10 mm shaft of the held gear
    clearance=0.0002,  # diametral: 8-box bore apothem 5.1 mm
    shaft_height=0.02,
    chamfer=0.0005,
    n_bore=8,
    ring_thickness=0.004,
    teeth=20,  # both gears, module 2 mm
    pitch_radius=0.02,
    addendum=0.002,  # tooth tip at 22 mm
    dedendum=0.0025,  # gap bottom (root) at 17.5 mm
    tooth_thickness=0.0024,  # tangential (box); gap at the pitch circle 3.88 mm
    thickness=0.008,  # both gears
    mate_frictionloss=0.05,  # N m, the mounted mating gear's hinge
    mate_damping=0.005,
    mate_armature=1e-4,
    mate_mass=0.06,
    mate_phase=0.4,  # mating gear out of mesh by this fraction of a tooth pitch
    angle_range_deg=9.0,  # per trial the mating gear starts U(-9, 9) deg off that: any tooth phase
    search_range=1.0,  # +- pitches of either gear's yaw the pair pruning allows for (held twist: a +-25 deg
    # reference turns the part about +-17 deg = 0.94 pitch; the mating gear: random start +-0.5
    # pitch, ended up to 20.7 deg = 1.15 pitch off nominal in 16-trial runs: up to 2.7 deg past
    # this range, more than the pruning's 0.5 mm margin (1.4 deg at the pitch circle), so a
    # tooth pair may be missing there; widening it means regenerating mesh.xml)
    grip_length=0.018,
    mass=0.06,
)


def _attrs(**kw) -> str:
    return " ".join(f'{k}="{v}"' for k, v in kw.items())


def _plate_open() -> list[str]:
    hx, hy, hz = _PLATE_HALF
    return [
        f'<body name="plate" pos="{_f(_PLATE_POS)}">',
        f'  <geom name="plate_top" type="box" size="{hx} {hy} {hz}" rgba=".4 .4 .5 1"/>',
    ]


def octagon_boxes(prefix: str, apothem: float, z0: float, z1: float, **attrs) -> list[str]:
    """A regular octagonal prism of ``apothem`` spanning ``z0..z1`` as the union of four
    boxes ``{prefix}0..3`` (half sizes ``apothem x apothem tan(22.5 deg)``, turned by
    0/45/90/135 degrees): each box's end faces are two opposite faces of the octagon and its
    corners are octagon vertices, so the union is exactly the octagon (two squares turned
    45 degrees would make an 8-pointed star reaching ``sqrt(2) apothem``)."""
    half_w = apothem * math.tan(math.pi / 8)
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    return [
        f'<geom name="{prefix}{i}" type="box" size="{apothem:.9g} {half_w:.9g} {(z1 - z0) / 2:.9g}" '
        f'pos="0 0 {(z0 + z1) / 2:.9g}" quat="{_f(_quat((0, 0, i * math.pi / 4)))}" {extra}/>'
        for i in range(4)
    ]


def chamfered_shaft(radius: float, height: float, chamfer: float, prefix: str = "shaft", **attrs) -> list[str]:
    """A round shaft of ``radius`` with a flat top and a ``chamfer``-wide lead-in, from primitives.

    The body origin is the centre of the shaft's top face; the shaft extends along ``-z``
    for ``height``. Geoms: ``{prefix}_tip0..3`` (:func:`octagon_boxes`), a flat-topped
    octagonal prism whose mean of face and vertex radii is ``radius - chamfer``, from the
    top down by ``radius``;
    ``{prefix}_shank``, a capsule of ``radius`` whose upper hemisphere reaches the top
    face. The outer profile is the octagon near the top, widening along the hemisphere to
    the full ``radius`` at depth ``radius``: a curved lead-in ``chamfer`` wide (radially),
    like the small chamfer of a turned shaft. A bore arriving more than about ``chamfer``
    off the axis lands on the flat top and stays there.
    """
    # octagon apothem a with (a + a / cos 22.5 deg) / 2 = radius - chamfer: the mean of its
    # face and vertex radii sits ``chamfer`` inside the shaft's radius
    a = (radius - chamfer) * 2 / (1 + 1 / math.cos(math.pi / 8))
    out = octagon_boxes(f"{prefix}_tip", a, -radius, 0.0, **attrs)
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    out.append(f'<geom name="{prefix}_shank" type="capsule" fromto="0 0 {-radius:.9g} 0 0 {-height:.9g}" '
               f'size="{radius:.9g}" {extra}/>')
    return out


SHAFT_GEOMS = tuple(f"shaft_tip{i}" for i in range(4)) + ("shaft_shank",)


# Constraint rows for only this many of the most-penetrating contact slots (MJX numeric
# max_contact_points; slots: gear 160, square 112, mesh 212). At most 36 penetrate at once
# in the scripted rollouts (seated: 16 on the seat + the bore on the shaft), so it is exact.
MAX_CONTACT_POINTS = 64


def _scene(model_name: str, part: HeldPart, world: list[str], pairs: list[tuple[str, str]]) -> str:
    """:func:`vicjax.sim.build.scene_xml` with the peg scene's physics and contact settings,
    the work pieces placed *after* the arm in the world body, so that the arm's joints keep
    ids 0..6 and qpos/dof addresses 0..6 (as in ``peg``) when a work piece has a joint."""
    xml = scene_xml(model_name, part, [], pairs, timestep=PEG["timestep"], contact=_CONTACT,
                    iterations=PEG["iterations"], ls_iterations=PEG["ls_iterations"],
                    max_contact_points=MAX_CONTACT_POINTS)
    marker = "  </worldbody>"
    if xml.count(marker) != 1:
        raise RuntimeError("unexpected scene_xml output: no unique </worldbody>")
    return xml.replace(marker, "\n".join("    " + w for w in world) + "\n" + marker)


def chamfered_square_shaft(half_side: float, height: float, chamfer: float, prefix: str = "sq_shaft",
                           **attrs) -> list[str]:
    """A square shaft (``2 half_side`` wide, ``height`` tall, base at the body origin) whose
    four top edges carry a 45-degree ``chamfer``, as the union of six boxes: ``{prefix}_box``
    up to ``height - chamfer``, ``{prefix}_top`` (``half_side - chamfer`` wide) above it, and
    ``{prefix}_ch0..3``, square bars turned 45 degrees about the edges whose outer faces
    are the chamfers (their other faces are inside the first two boxes)."""
    s, c, H = half_side, chamfer, height
    extra = " ".join(f'{k}="{v}"' for k, v in attrs.items())
    out = [
        f'<geom name="{prefix}_box" type="box" size="{s:.9g} {s:.9g} {(H - c) / 2:.9g}" pos="0 0 {(H - c) / 2:.9g}" '
        f'{extra}/>',
        f'<geom name="{prefix}_top" type="box" size="{s - c:.9g} {s - c:.9g} {c / 2:.9g}" pos="0 0 {H - c / 2:.9g}" '
        f'{extra}/>',
    ]
    h = c / math.sqrt(2)  # half side of the bar's square cross-section (half-diagonal = c)
    for k in range(4):
        a = k * math.pi / 2  # the edge's outward normal direction in the xy plane
        nx, ny = math.cos(a), math.sin(a)
        # bar along the edge (the body's local x after turning by a + pi/2), turned 45 deg
        quat = _f(_quat((math.pi / 4, 0.0, a + math.pi / 2)))
        out.append(
            f'<geom name="{prefix}_ch{k}" type="box" size="{s - c:.9g} {h:.9g} {h:.9g}" '
            f'pos="{(s - c) * nx:.9g} {(s - c) * ny:.9g} {H - c:.9g}" quat="{quat}" {extra}/>'
        )
    return out


SQUARE_SHAFT_GEOMS = ("sq_shaft_box", "sq_shaft_top") + tuple(f"sq_shaft_ch{k}" for k in range(4))


def _seat_boxes(prefix: str, n: int, k: int = 4) -> list[str]:
    """``k`` of the ``n`` bore boxes, evenly spread, that seat the part on the plate."""
    return [f"{prefix}{i}" for i in range(0, n, max(n // k, 1))][:k]


# --------------------------------------------------------------------------------------
# Task 2: the large gear onto its shaft.
# --------------------------------------------------------------------------------------
def gear_xml(p: dict = GEAR) -> str:
    """Task 2 ``gear``: the large gear (8-box bore) onto a flat-topped round shaft.

    Held body: bore boxes ``gbore0..`` (inner faces at ``shaft_radius + clearance / 2``)
    from the gear's bottom face (the part tip, held-frame z = 0) up by ``thickness``.
    Plate: the shaft (:func:`chamfered_shaft`: flat octagonal top, a 0.5 mm curved lead-in,
    capsule shank) standing ``shaft_height`` on the plate; site ``goal`` on the shaft's top face
    (z up), ``hole_bottom`` on the plate top. Pairs: every bore box with the five shaft
    geoms, four bore boxes with the plate top (the seat).
    """
    r, n = p["shaft_radius"], p["n_bore"]
    apothem = r + p["clearance"] / 2
    hz = _PLATE_HALF[2]
    th = p["thickness"]
    gear_vis = [
        f'<geom name="gear_vis" type="cylinder" size="{p["outer_radius"]} {th / 2}" pos="0 0 {-th / 2}" '
        f'group="1" rgba="{_GEAR_RGBA}"/>',
        f'<geom name="hub_vis" type="cylinder" size="{apothem + 0.006} {(p["grip_length"] - th) / 2}" '
        f'pos="0 0 {-(th + p["grip_length"]) / 2}" group="1" rgba="{_GEAR_RGBA}"/>',
    ]
    part = HeldPart(
        geoms=ring_of_boxes("gbore", apothem, p["ring_thickness"], -th, 0.0, n=n, rgba=_GEAR_RGBA) + gear_vis,
        grip_length=p["grip_length"],
        mass=p["mass"],
    )
    world = _plate_open() + [
        f'  <body name="shaft" pos="0 0 {hz + p["shaft_height"]}">',
        *["    " + g for g in chamfered_shaft(r, p["shaft_height"], p["chamfer"], rgba=_STEEL_RGBA)],
        "  </body>",
        f'  <site name="goal" pos="0 0 {hz + p["shaft_height"]}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    bore = [f"gbore{i}" for i in range(n)]
    pairs = [(b, s) for b in bore for s in SHAFT_GEOMS]
    pairs += [(b, "plate_top") for b in _seat_boxes("gbore", n)]
    return _scene("vicjax_gear", part, world, pairs)


# --------------------------------------------------------------------------------------
# Task 3: the square-bore gear onto the free-turning square shaft.
# --------------------------------------------------------------------------------------
def square_xml(p: dict = SQUARE) -> str:
    """Task 3 ``square``: a 4-box square socket onto a square shaft on a friction hinge.

    Held body: ``sqbore0..3`` (inner faces at ``half_side + clearance / 2``; in the held
    frame, whose x/y are the goal's y/x, so the socket is in line with the goal axes).
    Plate: body ``sq_shaft`` turned ``shaft_yaw_deg`` about the goal axis, with hinge
    ``shaft_hinge`` (z, ``frictionloss``, ``damping``, ``armature``) and the shaft's six
    boxes (:func:`chamfered_square_shaft`). Pairs: each socket box with the six shaft boxes
    and with the plate top.
    """
    s = p["half_side"]
    a = s + p["clearance"] / 2
    hz = _PLATE_HALF[2]
    th, H = p["thickness"], p["shaft_height"]
    vis = [
        f'<geom name="gear_vis" type="cylinder" size="{p["outer_radius"]} {th / 2}" pos="0 0 {-th / 2}" '
        f'group="1" rgba="{_GEAR_RGBA}"/>',
    ]
    part = HeldPart(
        geoms=ring_of_boxes("sqbore", a, p["wall"], -th, 0.0, n=4, rgba=_GEAR_RGBA) + vis,
        grip_length=p["grip_length"],
        mass=p["mass"],
    )
    yaw = math.radians(p["shaft_yaw_deg"])
    world = _plate_open() + [
        f'  <body name="sq_shaft" pos="0 0 {hz}" quat="{_f(_quat((0, 0, yaw)))}">',
        f'    <joint name="shaft_hinge" type="hinge" axis="0 0 1" '
        f'{_attrs(frictionloss=p["hinge_frictionloss"], damping=p["hinge_damping"], armature=p["hinge_armature"])}/>',
        f'    <inertial pos="0 0 {H / 2}" mass="{p["shaft_mass"]}" '
        f'diaginertia="{_f([p["shaft_mass"] * (4 * s * s + H * H) / 12] * 2 + [p["shaft_mass"] * 8 * s * s / 12])}"/>',
        *["    " + g for g in chamfered_square_shaft(s, H, p["chamfer"], rgba=_STEEL_RGBA)],
        "  </body>",
        f'  <site name="goal" pos="0 0 {hz + H}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    bore = [f"sqbore{i}" for i in range(4)]
    pairs = [(b, g) for b in bore for g in SQUARE_SHAFT_GEOMS] + [(b, "plate_top") for b in bore]
    return _scene("vicjax_square", part, world, pairs)


# --------------------------------------------------------------------------------------
# Task 4: gear teeth into mesh.
# --------------------------------------------------------------------------------------
def _tooth_boxes(p: dict) -> tuple[float, float, float]:
    """(radial centre, radial half length, tangential half thickness) of a box tooth."""
    r_in = p["pitch_radius"] - p["dedendum"]  # buried in the hub up to the root circle
    r_out = p["pitch_radius"] + p["addendum"]
    return (r_in + r_out) / 2, (r_out - r_in) / 2, p["tooth_thickness"] / 2


def _tooth_angles(n: int, phase: float) -> np.ndarray:
    return phase + 2 * np.pi * np.arange(n) / n


def prune_tooth_pairs(p: dict = MESH, samples: int = 41, margin: float = 0.0005) -> list[tuple[int, int]]:
    """Tooth pairs ``(held i, mate j)`` that can touch while the held gear's yaw stays within
    ``+- search_range`` pitches of nominal and the mating gear's within the same range of
    its mounted phase.

    Geometry in the goal frame: the held gear on the goal axis, its tooth ``i`` at angle
    ``2 pi i / n + alpha``; the mating gear at ``(2 R, 0)``, its tooth ``j`` at
    ``pi + (j + 1/2 + mate_phase) 2 pi / n + beta``. A pair is kept when, for some sampled
    ``(alpha, beta)``, the two teeth's radial centre segments come closer than the sum of
    their half thicknesses plus ``margin`` (a conservative box-box proximity test).
    """
    n = p["teeth"]
    rc, hl, ht = _tooth_boxes(p)
    pitch = 2 * np.pi / n
    rng = p["search_range"] * pitch
    al = np.linspace(-rng, rng, samples)
    c2 = np.array([2 * p["pitch_radius"], 0.0])
    s = np.linspace(-1.0, 1.0, 9)  # points along each tooth's radial centre line

    def seg(center, ang):  # [..., 9, 2]
        u = np.stack([np.cos(ang), np.sin(ang)], -1)[..., None, :]
        return center + (rc + hl * s[:, None]) * u

    keep = set()
    j = np.arange(n)
    for i in range(n):
        P = seg(np.zeros(2), 2 * np.pi * i / n + al)  # [S, 9, 2]
        b = np.pi + (j[:, None] + 0.5 + p["mate_phase"]) * pitch + al[None, :]  # [n, S]
        Q = seg(c2, b)  # [n, S, 9, 2]
        dmin = np.sqrt(((P[None, :, None, :, None, :] - Q[:, None, :, None, :, :]) ** 2).sum(-1)).min(axis=(1, 2, 3, 4))
        keep.update((i, int(jj)) for jj in np.nonzero(dmin < 2 * ht + margin)[0])
    return sorted(keep)


def _gear_teeth(prefix: str, n: int, phase: float, p: dict, in_held: bool, z0: float, z1: float,
                rgba: str) -> list[str]:
    """Box teeth at goal-frame angles ``phase + 2 pi k / n``; in the held body's frame when
    ``in_held`` (x/y of the goal swapped, z flipped: the angle maps to ``pi/2 - angle``)."""
    rc, hl, ht = _tooth_boxes(p)
    out = []
    for k, ang in enumerate(_tooth_angles(n, phase)):
        a = (np.pi / 2 - ang) if in_held else ang
        out.append(
            f'<geom name="{prefix}{k}" type="box" size="{hl:.9g} {ht:.9g} {(z1 - z0) / 2:.9g}" '
            f'pos="{rc * math.cos(a):.9g} {rc * math.sin(a):.9g} {(z0 + z1) / 2:.9g}" '
            f'quat="{_f(_quat((0, 0, a)))}" rgba="{rgba}"/>'
        )
    return out


def mesh_xml(p: dict = MESH) -> str:
    """Task 4 ``mesh``: a box-toothed gear onto its shaft, into mesh with a mounted gear.

    Held body: bore boxes ``mbore0..`` (an ``n_bore``-gon, inner faces at
    ``shaft_radius + clearance / 2``), teeth ``tooth0..`` (tooth ``i`` at goal-frame angle
    ``2 pi i / n``: tooth 0 points at the mating gear), a hub (visual). Plate: the held
    gear's shaft (as in ``gear``), the mating gear's body ``mate`` at ``(2 R, 0)`` in the
    goal frame on hinge ``mate_hinge`` (z, friction loss, damping) with teeth
    ``mtooth0..`` at ``pi + (j + 1/2 + mate_phase) pitch`` (in mesh when ``mate_phase``
    is an integer) and a hub. Pairs: bore boxes with the shaft geoms, four bore boxes with
    the plate top, and the tooth pairs of :func:`prune_tooth_pairs`.
    """
    r, n, nb = p["shaft_radius"], p["teeth"], p["n_bore"]
    apothem = r + p["clearance"] / 2
    hz = _PLATE_HALF[2]
    th = p["thickness"]
    pitch = 2 * np.pi / n
    hub_r = p["pitch_radius"] - p["dedendum"]
    held_geoms = ring_of_boxes("mbore", apothem, p["ring_thickness"], -th, 0.0, n=nb, rgba=_GEAR_RGBA)
    held_geoms += _gear_teeth("tooth", n, 0.0, p, True, -th, 0.0, _GEAR_RGBA)
    held_geoms += [
        f'<geom name="gear_vis" type="cylinder" size="{hub_r} {th / 2}" pos="0 0 {-th / 2}" group="1" '
        f'rgba="{_GEAR_RGBA}"/>',
    ]
    part = HeldPart(geoms=held_geoms, grip_length=p["grip_length"], mass=p["mass"])
    mate_phase = (0.5 + p["mate_phase"]) * pitch
    mate_teeth = _gear_teeth("mtooth", n, np.pi + mate_phase, p, False, 0.0, th, _STEEL_RGBA)
    # the goal frame's x axis is the plate's x axis (the goal site is not rotated)
    world = _plate_open() + [
        f'  <body name="shaft" pos="0 0 {hz + p["shaft_height"]}">',
        *["    " + g for g in chamfered_shaft(r, p["shaft_height"], p["chamfer"], rgba=_STEEL_RGBA)],
        "  </body>",
        f'  <body name="mate" pos="{2 * p["pitch_radius"]} 0 {hz}">',
        f'    <joint name="mate_hinge" type="hinge" axis="0 0 1" '
        f'{_attrs(frictionloss=p["mate_frictionloss"], damping=p["mate_damping"], armature=p["mate_armature"])}/>',
        f'    <geom name="mate_hub" type="cylinder" size="{hub_r} {th / 2}" pos="0 0 {th / 2}" '
        f'mass="{p["mate_mass"]}" group="1" rgba="{_STEEL_RGBA}"/>',
        *["    " + g.replace("/>", ' mass="0"/>') for g in mate_teeth],
        "  </body>",
        f'  <site name="goal" pos="0 0 {hz + p["shaft_height"]}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    pairs = [(f"mbore{i}", s) for i in range(nb) for s in SHAFT_GEOMS]
    pairs += [(b, "plate_top") for b in _seat_boxes("mbore", nb)]
    pairs += [(f"tooth{i}", f"mtooth{j}") for i, j in prune_tooth_pairs(p)]
    return _scene("vicjax_mesh", part, world, pairs)


GEARSET_SCENES = {"gear": gear_xml, "square": square_xml, "mesh": mesh_xml}


def write_gearset(folder: Path | None = None) -> list[Path]:
    """Write ``<folder>/{gear,square,mesh}.xml`` (default: the repository's ``mjcf/``)."""
    folder = build.mjcf_dir() if folder is None else Path(folder)
    out = []
    for name, fn in GEARSET_SCENES.items():
        path = folder / f"{name}.xml"
        path.write_text(fn())
        out.append(path)
    return out


# --------------------------------------------------------------------------------------
# Task registry entries.
# --------------------------------------------------------------------------------------
GEARSET_TASKS = {
    "gear": register_task(TaskSpec(
        name="gear", file="gear.xml", start_height=0.02, goal_depth=GEAR["shaft_height"],
        success_depth=GEAR["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=1.0,
        # as peg: the preload took Table I ours 3/100 -> 60/100, the peg's task-space loop (stiff
        # across the axis, soft along it) then 60/100 -> 81/96 in the tuning runs
        # (benchmarks/README.md, "Session 5"; a softer lateral loop lands off the shaft, a
        # stiffer one wedges the gear on it)
        loop_task_kp=PEG_LOOP_TASK_KP, loop_kn=30.0, init_wrench=PRELOAD_WRENCH)),
    "square": register_task(TaskSpec(
        name="square", file="square.xml", start_height=0.02, goal_depth=SQUARE["shaft_height"],
        success_depth=SQUARE["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0,
        work_angle_range_deg=SQUARE["angle_range_deg"])),
    "mesh": register_task(TaskSpec(
        name="mesh", file="mesh.xml", start_height=0.02, goal_depth=MESH["shaft_height"],
        success_depth=MESH["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0,
        work_angle_range_deg=MESH["angle_range_deg"])),
}



# --------------------------------------------------------------------------------------
# Host geometry helpers.
# --------------------------------------------------------------------------------------
def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``angle`` (rad) about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _goal_frame(env, cond) -> tuple[np.ndarray, np.ndarray]:
    """Nominal goal site pose (world) of ``cond``: ``(pos [3], R [3, 3])`` (host, float64)."""
    from vicjax.sim.env import _host_site

    return _host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))


def tool_pose(env, cond, height: float, yaw: float = 0.0, lateral=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(pos [3], R [3, 3])`` of the tool-centre point ``height`` above the goal
    entrance along the goal axis (negative: below), ``lateral [2]`` off the axis in the goal's
    x/y, turned ``yaw`` (rad) about the goal axis from the nominal goal orientation."""
    from vicjax.sim.env import TOOL_IN_GOAL

    gp, gR = _goal_frame(env, cond)
    axis = gR[:, 2]
    pos = gp + height * axis + gR[:, 0] * lateral[0] + gR[:, 1] * lateral[1]
    return pos, _rot_about(axis, yaw) @ gR @ TOOL_IN_GOAL


def _rot_err(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Rotation-vector error from ``R`` towards ``R_ref`` (small-angle, world frame)."""
    return 0.5 * sum(np.cross(R[:, i], R_ref[:, i]) for i in range(3))


def _equilibrium_q(env, cond, pos: np.ndarray, rot: np.ndarray, iters: int = 100) -> np.ndarray:
    """Joint angles holding the tcp at ``(pos, rot)`` that the weak-hybrid loop settles in:
    the pose constraint with the loop's joint-spring energy ``(q - q*)^T Kp (q - q*)``
    minimal over the arm's redundancy (no null-space torque left) — host, float64."""
    import mujoco

    from vicjax.sim.env import ik

    task = env.task
    m = task.mj_model
    d = mujoco.MjData(m)
    qs = np.asarray(cond.q_star, float)
    q = ik(task, pos, rot, q_init=qs)
    Winv = np.diag(1.0 / (np.asarray(env.gains.kp) * np.asarray(env.gains.s1)))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[list(task.qpos_adr)] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[task.tcp_site].reshape(3, 3)
        e = np.concatenate([pos - d.site_xpos[task.tcp_site], _rot_err(R, rot)])
        mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
        J = np.concatenate([jp, jr])[:, list(task.dof_adr)]
        Jw = Winv @ J.T @ np.linalg.inv(J @ Winv @ J.T)
        dq = Jw @ e + (np.eye(7) - Jw @ J) @ (qs - q) * 0.5
        q = q + dq
        if np.abs(dq).max() < 1e-12:
            break
    return q


def loop_wrench(env, cond, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``[6]`` wrench (world, at the tcp) of the weak-hybrid position loop at rest at the tool
    pose ``(pos, rot)``: ``(J^T)^+ (-S1 Kp (q - q*))`` at the loop's equilibrium joint angles
    for that pose (:func:`_equilibrium_q`; host, float64)."""
    from vicjax.control import loop_stiffness_torque
    from vicjax.sim.env import host_tcp_jacobian

    q = _equilibrium_q(env, cond, pos, rot)
    J = host_tcp_jacobian(env.task, q)
    tau = -np.asarray(env.gains.s1) * loop_stiffness_torque(env.gains, J, q - np.asarray(cond.q_star, float), xp=np)
    return np.linalg.lstsq(J.T, tau, rcond=None)[0]


def loop_damping(env, cond, height: float = 0.0) -> np.ndarray:
    """``[6, 6]`` Cartesian damping of the loop's ``-S1 Kd qd`` at the pose ``height`` above the
    entrance, ``D = (J^T)^+ S1 Kd J^+`` (wrench ``-D [v; omega]``), translational block only
    (the rotational rows and columns are zero)."""
    from vicjax.sim.env import host_tcp_jacobian

    pe, Re = tool_pose(env, cond, height)
    J = host_tcp_jacobian(env.task, _equilibrium_q(env, cond, pe, Re))
    Jp = np.linalg.pinv(J)
    D = Jp.T @ np.diag(np.asarray(env.gains.kd) * np.asarray(env.gains.s1)) @ Jp
    # Only the translational block: cancelling the wrist's rotational damping with a 20 Hz
    # estimate destabilises the light, heavily armatured wrist (the loop's damping acts
    # at every substep; a sampled cancellation of it lags by up to one control period).
    D[3:, :] = 0.0
    D[:, 3:] = 0.0
    return D


def loop_model(env, cond, height: float = 0.0, dp: float = 0.001, dr: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Linear model of :func:`loop_wrench` about the pose ``height`` above the goal entrance:
    ``(w0 [6], K [6, 6])`` with ``w(pose) ~ w0 + K [p - p_e; theta]`` (``theta`` the rotation
    vector from the entrance orientation), by central differences."""
    pe, Re = tool_pose(env, cond, height)
    w0 = loop_wrench(env, cond, pe, Re)
    K = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(3)
        e[i % 3] = 1.0
        if i < 3:
            wp = loop_wrench(env, cond, pe + dp * e, Re)
            wm = loop_wrench(env, cond, pe - dp * e, Re)
            K[:, i] = (wp - wm) / (2 * dp)
        else:
            wp = loop_wrench(env, cond, pe, _rot_about(e, dr) @ Re)
            wm = loop_wrench(env, cond, pe, _rot_about(e, -dr) @ Re)
            K[:, i] = (wp - wm) / (2 * dr)
    return w0, K


# --------------------------------------------------------------------------------------
# Scripted force-based strategy: press, search (spiral and/or twist), insert.
# --------------------------------------------------------------------------------------
class TwistParams(NamedTuple):
    """Parameters of the :func:`twist_search` policy (all arrays; a pytree).

    Attributes:
      goal: ``[3]`` nominal goal entrance (world); axis: ``[3]`` goal axis (out of the goal).
      lat: ``[2, 3]`` the goal's x and y axes (world).
      R_goal: ``[3, 3]`` nominal tool orientation at the goal (world).
      p_entry: ``[3]`` tcp at the entrance; w0 ``[6]``, K ``[6, 6]``: the weak-hybrid
        position loop's rest wrench there and its pose derivative (:func:`loop_model`),
        cancelled so that the policy's own impedance rules; D ``[6, 6]``: the loop's
        translational damping (:func:`loop_damping`; kept, not cancelled).
      start_height, v_desc, hover: the axial reference starts ``start_height`` above the
        entrance, descends at ``v_desc`` (m/s) to ``hover`` above it, stays there until
        ``t_search`` (the arm settles), then goes on down to the seated depth.
      press, insert_force: axial force cap before / after the part has dropped in (N).
      k_lat, d_lat, k_ax, d_ax: translational stiffness (N/m) and damping (N s/m).
      offset: ``[2]`` lateral aim off the nominal goal (goal x/y, m).
      yaw0: yaw aim about the goal axis (rad); yaw_amp, yaw_rate: twist search, a
        triangle wave of amplitude ``yaw_amp`` about ``yaw0`` at the angular speed
        ``yaw_rate`` (rad, rad/s): during the approach the yaw reference ramps from
        ``yaw0`` to ``yaw0 - yaw_amp`` (reached at ``t_ramp`` <= ``t_search``), from
        ``t_search`` on it sweeps up to ``yaw0 + yaw_amp`` and back, and so on. The
        policy is not told the work piece's angle: every sweep passes every orientation
        within ``yaw0 -+ yaw_amp``.
      yaw_phase: where the triangle wave starts at ``t_search``, in quarter periods: 0 at
        its low end (the approach ramps the reference there), 1 at ``yaw0`` going up (no
        ramp), 2 at the top, 3 at ``yaw0`` going down.
      t_ramp: time (s) the approach's yaw ramp ends (see ``yaw_amp``).
      release_depth: depth (m) past the entrance at which the yaw is released to the fit
        (the yaw reference becomes the current yaw: the faces or teeth that have caught
        the part turn it, or the free-turning work piece, into line).
      pitch, speed: spiral search pitch (m/turn) and speed along it (m/s).
      t_search: time (s) the search starts; insert_depth: depth (m) past the entrance that
        counts as "dropped in" (then lateral and yaw stiffness are released).
      spiral, twist: 1.0 / 0.0 switches of the two searches.
      goal_depth: seated depth (m).
      jam_moment, jam_lift: jam relief of the twist search (off when ``jam_moment`` is 0 or
        the twist is off): while the part has not
        dropped in (``release_depth``) and the filtered F/T reading's moment about the tool
        axis exceeds ``jam_moment`` (N m; a twist blocked by the work piece: the `mesh`
        gear's teeth wedged on the mating gear's), the axial push is replaced by a lift of
        ``jam_lift`` (N) until the moment falls, and the sweep goes on.
    """

    goal: object
    axis: object
    lat: object
    R_goal: object
    p_entry: object
    w0: object
    K: object
    D: object
    start_height: object
    v_desc: object
    hover: object
    press: object
    insert_force: object
    k_lat: object
    d_lat: object
    k_ax: object
    d_ax: object
    offset: object
    yaw0: object
    yaw_amp: object
    yaw_rate: object
    yaw_phase: object
    t_ramp: object
    release_depth: object
    pitch: object
    speed: object
    t_search: object
    insert_depth: object
    spiral: object
    twist: object
    goal_depth: object
    jam_moment: object
    jam_lift: object


# Per-task defaults of the strategy (see mjcf/README.md for the reasoning). The square and
# mesh sweeps search the work piece's unknown start angle (U(-45, 45) deg / any tooth
# phase per trial): the yaw lags the loop's rest orientation by ~0.4 s (the wrist's
# damping against the loop's stiffness), so the reference's amplitude exceeds the half
# period (45 deg / 9 deg) the sweep has to cover (measured: +-55 deg at 30 deg/s turns the
# part +-40 deg; +-25 deg at 40 deg/s about +-17 deg). Faster approach (30 mm/s, 0.2 s
# settle) leaves time for a full sweep of the 5 s episode.
STRATEGY = {
    # peg: a spiral of 0.5 mm pitch (the spoked tip's radial clearance is 0.35 mm) at 10 mm/s, held
    # with 2 kN/m: with the default 1 kN/m the part sticks on the face beside the bore (3 N press,
    # friction 0.3) and 38 of 48 trials seat, with 2 kN/m 48/48 and 254/256 (seeds 0 and 1 of
    # benchmarks/README.md, "Session 17"); "in" is 1 mm past the entrance: the strategy sees the
    # tip through the nominal grasp, 0.2 mm std off in depth, so a smaller threshold stops the
    # search of a part still on the face
    "peg": dict(spiral=True, pitch=0.0005, speed=0.01, k_lat=2000.0, insert_depth=0.001),
    "gear": dict(press=4.0, insert_force=8.0, spiral=True, twist=False, pitch=0.0004, speed=0.003),
    # square: the lateral gain holds the socket over the shaft against the misaligned
    # contact, which tips the socket over a corner of the shaft (1-1.5 mm off with 1000
    # N/m); 0.35 mm past the entrance (the socket in the chamfers, 0.5 mm) the yaw is
    # released and the push rises, so the chamfers can turn the shaft into line (nominal
    # start: 16/16 seated with it, 0/16 without: caught past the faces, the socket dragged
    # the shaft round at 3 N)
    "square": dict(press=3.0, insert_force=8.0, spiral=False, twist=True, yaw_amp=math.radians(55.0),
                   yaw_rate=math.radians(30.0), v_desc=0.03, settle=0.2, k_lat=3000.0, d_lat=40.0,
                   insert_depth=0.00035, release_depth=0.00035),
    # mesh: the bore slides onto the shaft first; "in" is when the teeth have meshed. Jam
    # relief: a sweep that wedges the teeth on the mating gear's (the moment about the axis
    # climbs to 2-6 N m against ~0.1 N m while sweeping; the part tilts 2 deg and stops) lifts
    # it with 2 N and lets its yaw go (paired runs, 3 x 64 trials: 173 -> 184 seated, none lost)
    "mesh": dict(press=3.0, insert_force=8.0, spiral=False, twist=True, yaw_amp=math.radians(25.0),
                 yaw_rate=math.radians(40.0), v_desc=0.03, settle=0.2,
                 insert_depth=MESH["shaft_height"] - MESH["thickness"] + 0.001, jam_moment=1.0, jam_lift=2.0),
}


def twist_search(env, cond=None, *, offset=(0.0, 0.0), yaw0: float = 0.0, search: bool = True,
                 start_height: float | None = None, v_desc: float = 0.015, hover: float = 0.002, settle: float = 0.5, press: float = 3.0,
                 insert_force: float = 8.0, k_lat: float = 1000.0, d_lat: float = 0.0, k_ax: float = 1000.0,
                 d_ax: float = 0.0, yaw_amp: float = 0.0,
                 yaw_rate: float = 0.0, pitch: float = 0.0004, speed: float = 0.003, t_search: float | None = None,
                 insert_depth: float = 0.001, release_depth: float | None = None, yaw_phase: float = 0.0,
                 spiral: bool = False,
                 twist: bool = False, jam_moment: float = 0.0, jam_lift: float = 0.0):
    """``(policy_fn, params)`` of the press / search / insert strategy for an ``opspace`` env.

    A Cartesian impedance about a reference pose, in the 6-D wrench action. Translation:
    the weak-hybrid position loop's stiffness and damping are cancelled by their linear
    model about the goal entrance (:func:`loop_model`, :func:`loop_damping`) and the tool
    is pulled laterally to the reference with ``k_lat``/``d_lat``. Orientation: no sampled
    feedback (a 20 Hz rotational loop destabilises the light, armatured wrist); the action
    moves the position loop's rest orientation to the reference (the nominal orientation
    turned by the yaw reference), and the loop, evaluated at every substep, holds it. Axially it follows a reference descending from ``start_height`` at ``v_desc``, the push
    capped at ``press`` (so on contact it presses lightly) and, once the tip is
    ``insert_depth`` past the entrance, at ``insert_force``. Searches while not yet in: a
    lateral Archimedean spiral around ``offset`` (``spiral``) and/or a twist about the goal
    axis, a triangle-wave yaw sweep ``yaw0 -+ yaw_amp`` (``twist``; the reference ramps to
    ``yaw0 - yaw_amp`` during the approach, so the first sweep after ``t_search`` crosses
    the whole range); once the tip is ``release_depth`` past the entrance (the part has
    dropped into the chamfers / between the teeth: the axial position has advanced) the
    yaw is released to the fit, once ``insert_depth`` past it the lateral stiffness too,
    and the push rises to ``insert_force``. Jam relief (``jam_moment > 0``, with the twist):
    while a moment about the tool axis beyond ``jam_moment`` says the twist is blocked, the
    part is lifted with ``jam_lift`` and its yaw let go. The work piece's angle is not an input: the
    sweep is a search, ended by the measured depth. Memoryless in ``(x, ft, t)``: it runs
    inside the batched rollout. ``search=False`` turns both searches off (a straight
    insertion at ``offset``/``yaw0``, yaw held).

    Args:
      env: an ``opspace`` :class:`vicjax.sim.env.MJXEnv`.
      cond: its condition (default ``env.default_condition()``); the strategy aims at the
        condition's *nominal* goal (the true goal may be off by the trial's goal error).
      others: see :class:`TwistParams` (SI units, angles in rad).

    Returns:
      ``(policy_fn, params)``: ``policy_fn(params, x [dX], ft [6], t, eps) -> [6]``.

    Raises:
      ValueError: ``env`` is not ``opspace``, a non-positive force / speed, a negative
        ``yaw_amp`` / ``yaw_rate`` / ``jam_moment`` / ``jam_lift``, or a twist with
        ``yaw_amp > 0`` and ``yaw_rate = 0``.
    """
    import jax.numpy as jnp

    if env.control != "opspace":
        raise ValueError(f"twist_search needs an 'opspace' environment, got control={env.control!r}")
    if press <= 0 or insert_force <= 0 or v_desc <= 0:
        raise ValueError("press, insert_force and v_desc must be positive")
    if yaw_amp < 0 or yaw_rate < 0 or (twist and search and yaw_amp > 0 and yaw_rate == 0):
        raise ValueError(f"yaw_amp and yaw_rate must be >= 0 (yaw_rate > 0 for a twist), got {yaw_amp}, {yaw_rate}")
    if jam_moment < 0 or jam_lift < 0:
        raise ValueError(f"jam_moment and jam_lift must be >= 0, got {jam_moment}, {jam_lift}")
    cond = env.default_condition() if cond is None else cond
    spec = env.task.spec
    h0 = spec.start_height if start_height is None else start_height
    gp, gR = _goal_frame(env, cond)
    pe, Re = tool_pose(env, cond, 0.0)
    w0, K = loop_model(env, cond)
    ts = ((h0 - hover) / v_desc + settle) if t_search is None else t_search
    t_ramp = min(yaw_amp / yaw_rate, ts) if yaw_rate > 0 else ts
    release = insert_depth if release_depth is None else release_depth
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = TwistParams(
        goal=f32(gp), axis=f32(gR[:, 2]), lat=f32(gR[:, :2].T), R_goal=f32(Re), p_entry=f32(pe), w0=f32(w0),
        K=f32(K), D=f32(loop_damping(env, cond)), start_height=f32(h0), v_desc=f32(v_desc), hover=f32(hover), press=f32(press),
        insert_force=f32(insert_force), k_lat=f32(k_lat), d_lat=f32(d_lat), k_ax=f32(k_ax), d_ax=f32(d_ax),
        offset=f32(offset), yaw0=f32(yaw0), yaw_amp=f32(max(yaw_amp, 1e-6)),
        yaw_rate=f32(yaw_rate), yaw_phase=f32(yaw_phase), t_ramp=f32(max(t_ramp, 1e-6)), release_depth=f32(release), pitch=f32(pitch), speed=f32(speed), t_search=f32(ts),
        insert_depth=f32(insert_depth), spiral=f32(1.0 if (spiral and search) else 0.0),
        twist=f32(1.0 if (twist and search) else 0.0), goal_depth=f32(spec.goal_depth),
        jam_moment=f32(jam_moment), jam_lift=f32(jam_lift),
    )
    return make_twist_policy(env.dt_control), params


def task_strategy(env, cond=None, **overrides):
    """:func:`twist_search` with the task's defaults of :data:`STRATEGY` (``overrides`` win)."""
    kw = dict(STRATEGY.get(env.task.spec.name, {}))
    kw.update(overrides)
    return twist_search(env, cond, **kw)


def _rotvec_err(ex, ey, ez, R_ref):
    import jax.numpy as jnp

    return 0.5 * (jnp.cross(ex, R_ref[:, 0]) + jnp.cross(ey, R_ref[:, 1]) + jnp.cross(ez, R_ref[:, 2]))


def _rot_about_jnp(axis, angle):
    import jax.numpy as jnp

    Kx = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * Kx + (1 - jnp.cos(angle)) * Kx @ Kx


@functools.lru_cache(maxsize=None)
def make_twist_policy(dt_control: float):
    """The memoryless ``policy_fn(params, x [32|38], ft [6], t, eps) -> F_tip [6]`` of
    :func:`twist_search` for control period ``dt_control``."""
    import jax.numpy as jnp

    from vicjax.sim.env import POINT_OFFSET

    def policy(p: TwistParams, x, ft, t, eps):
        del eps
        p0, p1, p2 = x[14:17], x[17:20], x[20:23]
        v0 = x[23:26]
        ex, ey = (p1 - p0) / POINT_OFFSET, (p2 - p0) / POINT_OFFSET
        ez = jnp.cross(ex, ey)
        time = t.astype(jnp.float32) * dt_control
        rel = p0 - p.goal
        height = rel @ p.axis
        inside = -height > p.insert_depth
        out = jnp.where(inside, 0.0, 1.0)
        lat_pos, lat_vel = p.lat @ rel, p.lat @ v0
        ax_vel = v0 @ p.axis
        tau = jnp.maximum(time - p.t_search, 0.0)
        # lateral: spiral search around the aim; released (damping only) once in
        s = tau * p.speed * p.spiral
        theta = jnp.sqrt(4 * jnp.pi * s / p.pitch)
        radius = p.pitch * theta / (2 * jnp.pi)
        ref = p.offset + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)])
        f_lat = out * p.k_lat * (ref - lat_pos) - p.d_lat * lat_vel
        # axial: impedance to a descending reference, push capped
        # (down to ``hover`` above the entrance, settle there until ``t_search``, go on down)
        h_ref = jnp.where(time < p.t_search, jnp.maximum(p.start_height - p.v_desc * time, p.hover),
                          p.hover - p.v_desc * (time - p.t_search))
        h_ref = jnp.maximum(h_ref, -p.goal_depth)
        cap = jnp.where(inside, p.insert_force, p.press)
        f_ax = jnp.maximum(p.k_ax * (h_ref - height) - p.d_ax * ax_vel, -cap)
        # jam relief: a twist blocked by the work piece (moment about the axis) lifts the part
        # and lets its yaw go (the wrist's twisting moment is what wedges it)
        dropped = -height > p.release_depth
        jammed = (p.twist * p.jam_moment > 0) & (jnp.abs(ft[5]) > p.jam_moment) & ~dropped
        f_ax = jnp.where(jammed, p.jam_lift, f_ax)
        # orientation: no sampled feedback (the wrist is light and heavily armatured); the
        # loop's rest orientation is moved to the nominal one turned by the yaw reference
        # (twist search: ramp to the low end during the approach, then a triangle wave
        # over yaw0 -+ yaw_amp; once dropped in, the current yaw, i.e. yaw left to the fit)
        u = p.yaw_rate * tau / p.yaw_amp + p.yaw_phase  # amplitudes swept since the low end (period 4)
        pre = time < p.t_search
        w_start = 1.0 - jnp.abs(jnp.mod(p.yaw_phase, 4.0) - 2.0)
        wave = jnp.where(pre, w_start * jnp.minimum(time / p.t_ramp, 1.0), 1.0 - jnp.abs(jnp.mod(u, 4.0) - 2.0))
        yaw_ref = p.yaw0 + p.twist * p.yaw_amp * wave
        yaw_now = -(_rotvec_err(ex, ey, ez, p.R_goal) @ p.axis)
        released = dropped | jammed
        yaw = jnp.where(released, yaw_now, yaw_ref)
        force = p.lat.T @ f_lat + f_ax * p.axis
        # cancel the position loop at (current position, reference orientation)
        dev = jnp.concatenate([p0 - p.p_entry, yaw * p.axis])
        loop = p.w0 + p.K @ dev
        return jnp.concatenate([force, jnp.zeros(3)]) - loop

    return policy


# --------------------------------------------------------------------------------------
# Kinematics-only baseline: tool-pose way-points -> IK -> joint PD (the paper's baseline).
# --------------------------------------------------------------------------------------
def mesh_yaw(p: dict = MESH) -> float:
    """Yaw (rad, about the goal axis) that brings the held gear's teeth into the mounted
    gear's gaps, nearest to zero: ``-mate_phase`` pitches, wrapped to ``(-1/2, 1/2]``."""
    frac = -p["mate_phase"] % 1.0
    frac = frac - 1.0 if frac > 0.5 else frac
    return 2 * math.pi / p["teeth"] * frac


# (height above the goal entrance (m), yaw about the goal axis (rad), time (s)) after the
# start pose (t = 0). Nominal geometry: the baseline knows where the model says things are.
WAYPOINTS = {
    "gear": ((0.002, 0.0, 1.2), (-GEAR["shaft_height"], 0.0, 2.7)),
    "square": ((0.002, 0.0, 1.0), (0.002, math.radians(SQUARE["shaft_yaw_deg"]), 1.8),
               (-SQUARE["shaft_height"], math.radians(SQUARE["shaft_yaw_deg"]), 3.3)),
    "mesh": ((0.002, 0.0, 1.0), (-(MESH["shaft_height"] - MESH["thickness"]) + 0.002, 0.0, 1.8),
             (-(MESH["shaft_height"] - MESH["thickness"]) + 0.002, mesh_yaw(), 2.5),
             (-MESH["shaft_height"], mesh_yaw(), 3.5)),
}


def waypoint_targets(env, cond=None, waypoints=None) -> tuple[np.ndarray, np.ndarray]:
    """Joint way-points of the kinematics-only baseline: ``(q [K, 7], t [K])``.

    ``q[0]`` is the condition's start ``q0`` (t = 0); the others are the IK (host,
    float64) of the tool poses of ``waypoints`` (default ``WAYPOINTS[task]``): height above
    the nominal goal entrance along its axis and yaw about it (:func:`tool_pose`).

    Raises:
      KeyError: no default way-points for the task; ValueError: times not increasing.
    """
    from vicjax.sim.env import ik

    cond = env.default_condition() if cond is None else cond
    wps = WAYPOINTS[env.task.spec.name] if waypoints is None else waypoints
    ts = np.array([0.0] + [w[2] for w in wps])
    if np.any(np.diff(ts) <= 0):
        raise ValueError(f"way-point times must increase, got {ts}")
    qs = [np.asarray(cond.q0, float)]
    for h, yaw, _ in wps:
        pos, rot = tool_pose(env, cond, h, yaw)
        qs.append(ik(env.task, pos, rot, q_init=qs[-1]))
    return np.stack(qs), ts


def waypoint_baseline(env, cond=None, waypoints=None):
    """``(policy_fn, params)`` of the kinematics-only baseline for a ``joint_pd`` env: the
    way-points of :func:`waypoint_targets`, piecewise linear in joint space, tracked by the
    stiff joint PD loop (:func:`vicjax.sim.scripted.make_waypoint_policy`).

    Raises:
      ValueError: ``env`` is not a ``joint_pd`` environment.
    """
    import jax.numpy as jnp

    from vicjax.sim.scripted import WaypointParams, make_waypoint_policy

    if env.control != "joint_pd":
        raise ValueError(f"waypoint_baseline needs a 'joint_pd' environment, got control={env.control!r}")
    q, t = waypoint_targets(env, cond, waypoints)
    params = WaypointParams(q=jnp.asarray(q, jnp.float32), t=jnp.asarray(t, jnp.float32))
    return make_waypoint_policy(env.dt_control), params


__all__ = [
    "GEAR", "GEARSET_SCENES", "GEARSET_TASKS", "MESH", "SQUARE", "STRATEGY", "TwistParams", "WAYPOINTS",
    "chamfered_shaft", "chamfered_square_shaft", "gear_xml", "loop_damping", "loop_model", "loop_wrench",
    "make_twist_policy", "mesh_xml", "mesh_yaw", "octagon_boxes", "prune_tooth_pairs", "square_xml",
    "task_strategy", "tool_pose", "twist_search", "waypoint_baseline", "waypoint_targets", "write_gearset",
]


if __name__ == "__main__":  # pragma: no cover
    for path in write_gearset():
        print("wrote", path)
