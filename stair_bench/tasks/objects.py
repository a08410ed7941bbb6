"""Building blocks for task objects: contact materials, collision pieces, trimesh visuals.

Collision uses MuJoCo primitives only (boxes, cylinders, capsules), so every contact is one of
MuJoCo's analytic or convex pairs and a clearance is exactly what the numbers say: a hollow
part is a ring of boxes whose inner faces sit at the stated inner radius. Each body gets one
visual mesh per colour, built with trimesh from the same dimensions and merged (one draw call
per colour: the renderer pays per draw, see render_meshes.py).

Contact softness is what decides whether a millimetre tolerance survives in simulation. With
MuJoCo's defaults (solref 0.02, solimp 0.9-0.95) a pressed part sinks several millimetres and
is squeezed into a slot it should not fit. Task materials therefore carry a stiff solref and
near-hard solimp, and a priority above the robot's and table's geoms, so MuJoCo uses the task
material's parameters for every contact it is part of.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import trimesh

from stair_bench.geometry import pose_matrix

#: Stiff contact: time constant 4 ms (>= 2 timesteps at the 2 ms step; MuJoCo needs that to
#: stay stable), impedance 0.99 -> 0.999 over 0.5 mm of penetration.
STIFF_SOLREF = (0.004, 1.0)
STIFF_SOLIMP = (0.99, 0.999, 0.0005, 0.5, 2.0)
VISUAL_GROUP = 2  # shown by default, like Menagerie's visual geoms
COLLISION_GROUP = 3  # hidden by default


@dataclasses.dataclass(frozen=True)
class Material:
    """Mass density and contact behaviour of one object material."""

    density: float  # kg/m^3
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)  # sliding, torsional, rolling
    condim: int = 4  # torsional friction: a pinched coin or key does not swing in the grip
    solref: tuple[float, float] = STIFF_SOLREF
    solimp: tuple[float, float, float, float, float] = STIFF_SOLIMP


PLASTIC = Material(density=1050.0, friction=(0.9, 0.005, 0.0001))  # ABS (Lego, pens)
CERAMIC = Material(density=2300.0, friction=(0.8, 0.005, 0.0001))
METAL = Material(density=7800.0, friction=(0.7, 0.005, 0.0001))  # steel
BRASS = Material(density=8500.0, friction=(0.6, 0.005, 0.0001))  # keys, coins
HOLLOW_PLASTIC = Material(density=350.0, friction=(0.9, 0.005, 0.0001))  # a moulded brick as a solid
PLANT = Material(density=600.0, friction=(1.0, 0.005, 0.0001))  # a flower stem
WOOD = Material(density=700.0, friction=(0.8, 0.005, 0.0001))

RGBA = tuple[float, float, float, float]


def axis_quat(axis: str) -> tuple[float, float, float, float]:
    """Quaternion turning a primitive's z axis onto the body's `axis` ('x', 'y' or 'z')."""
    s = np.sqrt(0.5)
    return {"x": (s, 0.0, s, 0.0), "y": (s, -s, 0.0, 0.0), "z": (1.0, 0.0, 0.0, 0.0)}[axis]


class Part:
    """One body's geometry: collision primitives plus the visual meshes that match them.

    Add pieces, then call `finish()` once to add the merged visual meshes to the spec.
    """

    def __init__(self, spec: mujoco.MjSpec, body: mujoco.MjsBody, name: str, material: Material, rgba: RGBA) -> None:
        self.spec, self.body, self.name = spec, body, name
        self.material, self.rgba = material, rgba
        self._visuals: dict[RGBA, list[trimesh.Trimesh]] = {}
        self._count = 0

    def _geom(self, kind: mujoco.mjtGeom, size, pos, quat, collide: bool, **extra) -> mujoco.MjsGeom:
        m = self.material
        self._count += 1
        geom = self.body.add_geom(
            name=f"{self.name}_c{self._count}",
            type=kind,
            size=list(size),
            pos=list(pos),
            quat=list(quat),
            density=m.density,
            friction=list(m.friction),
            condim=m.condim,
            solref=list(m.solref),
            solimp=list(m.solimp),
            priority=1,
            group=COLLISION_GROUP,
            **extra,
        )
        if not collide:
            geom.contype = geom.conaffinity = 0
        return geom

    def visual(self, mesh: trimesh.Trimesh, rgba: RGBA | None = None) -> None:
        """A visual-only mesh in body coordinates."""
        self._visuals.setdefault(tuple(rgba or self.rgba), []).append(mesh)

    def box(self, half, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba: RGBA | None = None, collide=True, visual=True, **extra):
        geom = self._geom(mujoco.mjtGeom.mjGEOM_BOX, half, pos, quat, collide, **extra)
        if visual:
            self.visual(trimesh.creation.box(2 * np.asarray(half, float), pose_matrix(pos, quat)), rgba)
        return geom

    def cylinder(self, radius, half_height, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=None, collide=True, **extra):
        """A cylinder about the primitive's z axis (`quat` turns it; see `axis_quat`)."""
        geom = self._geom(mujoco.mjtGeom.mjGEOM_CYLINDER, (radius, half_height, 0), pos, quat, collide, **extra)
        mesh = trimesh.creation.cylinder(radius, 2 * half_height, sections=24, transform=pose_matrix(pos, quat))
        self.visual(mesh, rgba)
        return geom

    def capsule(self, radius, half_length, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=None, collide=True, **extra):
        geom = self._geom(mujoco.mjtGeom.mjGEOM_CAPSULE, (radius, half_length, 0), pos, quat, collide, **extra)
        mesh = trimesh.creation.capsule(2 * half_length, radius, count=[12, 12])
        mesh.apply_transform(pose_matrix(pos, quat))
        self.visual(mesh, rgba)
        return geom

    def convex(self, mesh: trimesh.Trimesh, rgba=None, collide=True, **extra) -> mujoco.MjsGeom:
        """A convex mesh piece (MuJoCo collides its convex hull), given in body coordinates."""
        self._count += 1
        asset = self.spec.add_mesh(name=f"{self.name}_m{self._count}")
        asset.uservert = np.asarray(mesh.vertices, np.float32).ravel().tolist()
        asset.userface = np.asarray(mesh.faces, np.int32).ravel().tolist()
        geom = self._geom(mujoco.mjtGeom.mjGEOM_MESH, (0, 0, 0), (0, 0, 0), (1, 0, 0, 0), collide, **extra)
        geom.meshname = asset.name
        self.visual(mesh, rgba)
        return geom

    def ring(
        self,
        inner_radius: float,
        wall: float,
        z0: float,
        z1: float,
        pieces: int = 16,
        flare: float = 0.0,
        rgba: RGBA | None = None,
        visual: bool = True,
    ) -> list[mujoco.MjsGeom]:
        """A hollow cylinder (or, with `flare` [m of radius gained from z0 to z1], a cone wall)
        about the body's z axis, from `pieces` boxes. The boxes' inner faces lie at
        `inner_radius` (the polygon's apothem: the bore's true clearance); the visual is a
        smooth revolved wall with the same radii."""
        geoms = []
        height = z1 - z0
        slant = np.hypot(height, flare)
        tilt = np.arctan2(flare, height)
        r_mid = inner_radius + flare / 2 + wall / 2 * np.cos(tilt)
        half_w = (inner_radius + flare / 2 + wall) * np.tan(np.pi / pieces) * 1.02
        for k in range(pieces):
            a = 2 * np.pi * k / pieces
            q_yaw = np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])
            q_tilt = np.array([np.cos(tilt / 2), 0, np.sin(tilt / 2), 0])  # top leans outward
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, q_yaw, q_tilt)
            pos = (r_mid * np.cos(a), r_mid * np.sin(a), (z0 + z1) / 2)
            geoms.append(self._geom(mujoco.mjtGeom.mjGEOM_BOX, (wall / 2, half_w, slant / 2), pos, quat, True))
        if visual:
            r0, r1 = inner_radius, inner_radius + flare
            profile = [[r0, z0], [r0 + wall, z0], [r1 + wall, z1], [r1, z1], [r0, z0]]
            self.visual(trimesh.creation.revolve(np.array(profile), sections=32), rgba)
        return geoms

    def finish(self) -> None:
        """Add one merged visual mesh per colour to the spec (call once, after all pieces)."""
        for i, (rgba, meshes) in enumerate(self._visuals.items()):
            merged = trimesh.util.concatenate(meshes)
            mesh = self.spec.add_mesh(name=f"{self.name}_vis{i}", inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
            mesh.uservert = np.asarray(merged.vertices, np.float32).ravel().tolist()
            mesh.userface = np.asarray(merged.faces, np.int32).ravel().tolist()
            self.body.add_geom(
                name=f"{self.name}_vis{i}",
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=mesh.name,
                rgba=list(rgba),
                contype=0,
                conaffinity=0,
                density=0.0,
                group=VISUAL_GROUP,
            )


def task_geoms(model: mujoco.MjModel, bodies: list[int]) -> np.ndarray:
    """Ids of the collision geoms on these bodies."""
    on = np.isin(model.geom_bodyid, bodies)
    return np.flatnonzero(on & ((model.geom_contype != 0) | (model.geom_conaffinity != 0)))


def max_penetration(data: mujoco.MjData, geoms: np.ndarray | None = None) -> float:
    """Deepest current contact penetration [m] (0 if none), among contacts touching `geoms`."""
    if data.ncon == 0:
        return 0.0
    dist = data.contact.dist[: data.ncon]
    if geoms is not None:
        pair = data.contact.geom[: data.ncon]
        dist = dist[np.isin(pair, geoms).any(axis=1)]
    return float(max(0.0, -dist.min())) if dist.size else 0.0
