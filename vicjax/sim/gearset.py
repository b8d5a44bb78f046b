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

The module also registers the three tasks (:data:`GEARSET_TASKS`) in the task registry.
The scripted strategies that solve them (the kinematics-only baseline's way-points, the
press-and-search strategy) are in :mod:`vicjax.sim.scripted`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vicjax.sim import build
from vicjax.sim.build import PEG, HeldPart, fmt, ring_of_boxes, rpy_quat, scene_xml
from vicjax.sim.tasks import PEG_CONTROLLER, TaskSpec, register_task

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
PAPER_RESET_PLAY_DEG = 3.0
"""Half width (deg) of the work piece's start angle under the paper's reset protocol: the angle
a part that stayed where it was assembled keeps after the held part is lifted off and the set is
reset by hand ("within a few degrees")."""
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
        f'<body name="plate" pos="{fmt(_PLATE_POS)}">',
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
        f'pos="0 0 {(z0 + z1) / 2:.9g}" quat="{fmt(rpy_quat((0, 0, i * math.pi / 4)))}" {extra}/>'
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
        quat = fmt(rpy_quat((math.pi / 4, 0.0, a + math.pi / 2)))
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
        f'  <body name="sq_shaft" pos="0 0 {hz}" quat="{fmt(rpy_quat((0, 0, yaw)))}">',
        f'    <joint name="shaft_hinge" type="hinge" axis="0 0 1" '
        f'{_attrs(frictionloss=p["hinge_frictionloss"], damping=p["hinge_damping"], armature=p["hinge_armature"])}/>',
        f'    <inertial pos="0 0 {H / 2}" mass="{p["shaft_mass"]}" '
        f'diaginertia="{fmt([p["shaft_mass"] * (4 * s * s + H * H) / 12] * 2 + [p["shaft_mass"] * 8 * s * s / 12])}"/>',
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
            f'quat="{fmt(rpy_quat((0, 0, a)))}" rgba="{rgba}"/>'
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
        # as peg: the preload and the peg's task-space loop (stiff across the axis, soft along
        # it); Table I's "ours" seats 3/100 trials without either, 60/100 with the preload alone,
        # 81/96 with both (a softer lateral loop lands off the shaft, a stiffer one wedges the
        # gear on it)
        **PEG_CONTROLLER)),
    "square": register_task(TaskSpec(
        name="square", file="square.xml", start_height=0.02, goal_depth=SQUARE["shaft_height"],
        success_depth=SQUARE["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0,
        work_angle_range_deg=SQUARE["angle_range_deg"],
        # the paper's reset: the shaft stays aligned with the lifted gear's bore (its faces
        # in line with the goal axes, -shaft_yaw_deg off the scene's nominal), within 3 deg
        paper_work_angle_deg=(-SQUARE["shaft_yaw_deg"], PAPER_RESET_PLAY_DEG),
        # peg's loop and preload, as gear: on the diagonal loop the socket stops 1-2 mm short of
        # seated (no training sample seated in 10 iterations under the paper protocol); the
        # scripted yaw sweep keeps the diagonal loop it is tuned on
        **PEG_CONTROLLER, search_joint_loop=True)),
    "mesh": register_task(TaskSpec(
        name="mesh", file="mesh.xml", start_height=0.02, goal_depth=MESH["shaft_height"],
        success_depth=MESH["shaft_height"] - 0.001, success_lateral=0.0005, success_tilt_deg=2.0,
        work_angle_range_deg=MESH["angle_range_deg"],
        # the paper's reset: the mounted gear stays where it meshed with the held gear at its
        # nominal yaw (mate_phase pitches back), within 3 deg
        paper_work_angle_deg=(-MESH["mate_phase"] * 360.0 / MESH["teeth"], PAPER_RESET_PLAY_DEG),
        **PEG_CONTROLLER, search_joint_loop=True)),
}


def mesh_yaw(p: dict = MESH) -> float:
    """Yaw (rad, about the goal axis) that brings the held gear's teeth into the mounted
    gear's gaps, nearest to zero: ``-mate_phase`` pitches, wrapped to ``(-1/2, 1/2]``."""
    frac = -p["mate_phase"] % 1.0
    frac = frac - 1.0 if frac > 0.5 else frac
    return 2 * math.pi / p["teeth"] * frac

__all__ = [
    "GEAR", "GEARSET_SCENES", "GEARSET_TASKS", "MAX_CONTACT_POINTS", "MESH", "SHAFT_GEOMS", "SQUARE",
    "SQUARE_SHAFT_GEOMS", "chamfered_shaft", "chamfered_square_shaft", "gear_xml", "mesh_xml", "mesh_yaw",
    "octagon_boxes", "prune_tooth_pairs", "square_xml", "write_gearset",
]


if __name__ == "__main__":  # pragma: no cover
    for path in write_gearset():
        print("wrote", path)
