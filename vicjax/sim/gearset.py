"""Tasks 2-4 of the gear set: ``gear``, ``square`` and ``mesh`` (variations of ``peg``).

Every scene is the ``peg`` scene of :mod:`vicjax.sim.build` (same arm, gripper, F/T
sensor, base plate, physics options and contact settings, explicit contact ``<pair>``s
only) with another held part and other work pieces on the plate:

- :func:`gear_xml` — Task 2 ``gear``: the large gear (a 12-box bore, 12 mm nominal) onto a
  round, flat-topped 12 mm shaft; diametral clearance 0.08 mm (the tightest fit of the
  set, paper: "tighter than 0.1 mm").
- :func:`square_xml` — Task 3 ``square``: the small gear with an 8 mm square bore (four
  boxes) onto an 8 mm square shaft standing on a hinge with friction loss and damping:
  the shaft turns freely at contact, and stands 20 degrees off the gear's nominal
  orientation, so the gear must be turned into line with the shaft's faces.
- :func:`mesh_xml` — Task 4 ``mesh``: a 20-tooth gear (an 8-box bore on a round 10 mm
  shaft, box teeth) going down next to an already mounted 20-tooth mating gear (on a
  hinge with friction), whose teeth must fall into the mating gear's gaps; the mating
  gear stands 0.4 tooth pitch out of mesh. Only tooth pairs that can touch within the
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
from vicjax.sim.build import PEG, TABLE_Z, HeldPart, _f, _quat, octagon_peg, ring_of_boxes, scene_xml
from vicjax.sim.tasks import TaskSpec, register_task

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
    thickness=0.01,  # gear (bore length)
    ring_thickness=0.004,  # radial wall of the bore boxes
    n_bore=12,
    outer_radius=0.03,  # visual
    grip_length=0.02,  # gear bottom to the fingertips (a 10 mm hub above the gear)
    mass=0.08,
)
SQUARE = dict(
    half_side=0.004,  # 8 mm square shaft
    clearance=0.0002,  # diametral (0.1 mm a side): socket half side 4.1 mm
    shaft_height=0.015,
    shaft_yaw_deg=20.0,  # the shaft's faces off the gear's nominal orientation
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
    search_range=0.6,  # +- pitches of held-gear yaw the pair pruning allows for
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


def _seat_boxes(prefix: str, n: int, k: int = 4) -> list[str]:
    """``k`` of the ``n`` bore boxes, evenly spread, that seat the part on the plate."""
    return [f"{prefix}{i}" for i in range(0, n, max(n // k, 1))][:k]


# --------------------------------------------------------------------------------------
# Task 2: the large gear onto its shaft.
# --------------------------------------------------------------------------------------
def gear_xml(p: dict = GEAR) -> str:
    """Task 2 ``gear``: the large gear (12-box bore) onto a flat-topped round shaft.

    Held body: bore boxes ``gbore0..`` (inner faces at ``shaft_radius + clearance / 2``)
    from the gear's bottom face (the part tip, held-frame z = 0) up by ``thickness``.
    Plate: the shaft (:func:`vicjax.sim.build.octagon_peg`: flat octagonal top, capsule
    shank) standing ``shaft_height`` on the plate; site ``goal`` on the shaft's top face
    (z up), ``hole_bottom`` on the plate top. Pairs: every bore box with the three shaft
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
        *["    " + g for g in octagon_peg(r, p["shaft_height"], prefix="shaft", rgba=_STEEL_RGBA)],
        "  </body>",
        f'  <site name="goal" pos="0 0 {hz + p["shaft_height"]}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    bore = [f"gbore{i}" for i in range(n)]
    pairs = [(b, s) for b in bore for s in ("shaft_tip0", "shaft_tip1", "shaft_shank")]
    pairs += [(b, "plate_top") for b in _seat_boxes("gbore", n)]
    return scene_xml("vicjax_gear", part, world, pairs, timestep=PEG["timestep"], contact=_CONTACT)


# --------------------------------------------------------------------------------------
# Task 3: the square-bore gear onto the free-turning square shaft.
# --------------------------------------------------------------------------------------
def square_xml(p: dict = SQUARE) -> str:
    """Task 3 ``square``: a 4-box square socket onto a square shaft on a friction hinge.

    Held body: ``sqbore0..3`` (inner faces at ``half_side + clearance / 2``; in the held
    frame, whose x/y are the goal's y/x, so the socket is in line with the goal axes).
    Plate: body ``sq_shaft`` turned ``shaft_yaw_deg`` about the goal axis, with hinge
    ``shaft_hinge`` (z, ``frictionloss``, ``damping``, ``armature``) and the box
    ``sq_shaft_box``. Pairs: each socket box with the shaft box and with the plate top.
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
        f'    <geom name="sq_shaft_box" type="box" size="{s} {s} {H / 2}" pos="0 0 {H / 2}" '
        f'mass="{p["shaft_mass"]}" rgba="{_STEEL_RGBA}"/>',
        "  </body>",
        f'  <site name="goal" pos="0 0 {hz + H}" size="0.003" group="3"/>',
        f'  <site name="hole_bottom" pos="0 0 {hz}" size="0.003" group="3"/>',
        "</body>",
    ]
    bore = [f"sqbore{i}" for i in range(4)]
    pairs = [(b, "sq_shaft_box") for b in bore] + [(b, "plate_top") for b in bore]
    return scene_xml("vicjax_square", part, world, pairs, timestep=PEG["timestep"], contact=_CONTACT)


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


def prune_tooth_pairs(p: dict = MESH, samples: int = 61, margin: float = 0.0005) -> list[tuple[int, int]]:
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
    for i in range(n):
        a = 2 * np.pi * i / n + al  # [S]
        P = seg(np.zeros(2), a)  # [S, 9, 2]
        for j in range(n):
            b = np.pi + (j + 0.5 + p["mate_phase"]) * pitch + al
            Q = seg(c2, b)  # [S, 9, 2]
            d = np.linalg.norm(P[:, None, :, None, :] - Q[None, :, None, :, :], axis=-1).min()
            if d < 2 * ht + margin:
                keep.add((i, j))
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
        *["    " + g for g in octagon_peg(r, p["shaft_height"], prefix="shaft", rgba=_STEEL_RGBA)],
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
    pairs = [(f"mbore{i}", s) for i in range(nb) for s in ("shaft_tip0", "shaft_tip1", "shaft_shank")]
    pairs += [(b, "plate_top") for b in _seat_boxes("mbore", nb)]
    pairs += [(f"tooth{i}", f"mtooth{j}") for i, j in prune_tooth_pairs(p)]
    return scene_xml("vicjax_mesh", part, world, pairs, timestep=PEG["timestep"], contact=_CONTACT)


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
        success_depth=GEAR["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=1.0)),
    "square": register_task(TaskSpec(
        name="square", file="square.xml", start_height=0.02, goal_depth=SQUARE["shaft_height"],
        success_depth=SQUARE["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0)),
    "mesh": register_task(TaskSpec(
        name="mesh", file="mesh.xml", start_height=0.02, goal_depth=MESH["shaft_height"],
        success_depth=MESH["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0)),
}


if __name__ == "__main__":  # pragma: no cover
    for path in write_gearset():
        print("wrote", path)
