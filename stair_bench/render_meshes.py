"""Lean render meshes for the PiPER: one decimated, merged, palette-textured mesh per link.

Why: on a CPU renderer (EGL + Mesa llvmpipe) Menagerie's PiPER costs ~693k triangles and ~78
draw calls per arm, about 10 frames/s per camera at 128x128. Draw calls cost ~0.05 ms each
here, so decimating alone is not enough: every link's visual parts are merged into a single
mesh, and their materials become texels of a small palette texture addressed by texture
coordinates, so each link is one draw call with its original colours.

Collision geoms in Menagerie's PiPER are capsules fitted to the link meshes at compile time.
We record the fitted capsules once, so the lean arm compiles with no mesh files at all
(0.8 s -> milliseconds per arm): the physics is the same, geometry for geometry.

Everything is built from the compiled Menagerie model on first use and cached per machine,
keyed by the model's Menagerie tree id and the settings below.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import pathlib
import warnings

import mujoco
import numpy as np

from stair_bench.paths import atomic_write, cache_dir

#: Bump when the cached content would change for the same inputs.
RENDER_MESH_VERSION = 1
#: Faces kept per link after simplification (the whole link, all materials together).
FACES_PER_LINK = 240
#: Fewest faces one piece's hull may shrink to.
MIN_FACES_PER_PIECE = 12
#: Pieces smaller than this (bounding-box diagonal [m]) are dropped: under 2 px at 128x128.
MIN_PIECE_M = 0.01
VISUAL_GROUP = 2
COLLISION_GROUP = 3
PALETTE_TEXTURE = "piper_palette"
PALETTE_MATERIAL = "piper_palette_mat"


@dataclasses.dataclass(frozen=True)
class LinkMesh:
    """One link's merged render mesh in that link's body frame."""

    vert: np.ndarray  # (n, 3) float32, metres
    face: np.ndarray  # (k, 3) int32
    texcoord: np.ndarray  # (n, 2) float32, centre of the palette texel of each vertex's material


@dataclasses.dataclass(frozen=True)
class CollisionFit:
    """A collision primitive that Menagerie fits to a mesh at compile time, made explicit."""

    body: str
    index: int  # position among the body's collision geoms, in spec order
    type: int
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray


@dataclasses.dataclass(frozen=True)
class LeanArm:
    links: dict[str, LinkMesh]
    palette: np.ndarray  # (k, 3) uint8 colours, one texel per Menagerie material
    collision: list[CollisionFit]

    @property
    def num_faces(self) -> int:
        return sum(len(m.face) for m in self.links.values())


def _simplify(vert: np.ndarray, face: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """A low-poly stand-in for one material's parts of a link, with about `budget` faces.

    Menagerie's visual meshes are open, non-manifold shells made of many small pieces, which
    quadric decimation cannot reduce far (it keeps every boundary). So each connected piece
    larger than MIN_PIECE_M becomes its convex hull (closed, so it decimates cleanly) and the
    hulls share the budget by surface area; smaller pieces (screws, labels) are invisible at
    policy resolutions and dropped.
    """
    import trimesh

    pieces = [p for p in trimesh.Trimesh(vert, face, process=True).split(only_watertight=False)]
    hulls = [p.convex_hull for p in pieces if len(p.vertices) >= 4 and np.linalg.norm(p.extents) > MIN_PIECE_M]
    area = sum(h.area for h in hulls)
    verts, faces, offset = [], [], 0
    for hull in hulls:
        target = max(MIN_FACES_PER_PIECE, round(budget * hull.area / area))
        if len(hull.faces) > target:
            hull = hull.simplify_quadric_decimation(face_count=target)
        verts.append(np.asarray(hull.vertices, np.float32))
        faces.append(np.asarray(hull.faces, np.int32) + offset)
        offset += len(hull.vertices)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    return np.concatenate(verts), np.concatenate(faces)


def _geom_in_body(model: mujoco.MjModel, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """A mesh geom's vertices in its body's frame, and its faces."""
    mesh = model.geom_dataid[geom]
    v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[geom])
    vert = model.mesh_vert[v0 : v0 + nv] @ rot.reshape(3, 3).T + model.geom_pos[geom]
    return vert, model.mesh_face[f0 : f0 + nf].copy()


def build_lean_arm(model: mujoco.MjModel, faces_per_link: int = FACES_PER_LINK) -> LeanArm:
    """Merge and decimate the visual geoms of a compiled single-arm model, link by link."""
    materials = sorted({int(model.geom_matid[g]) for g in range(model.ngeom) if model.geom_group[g] == VISUAL_GROUP})
    texel = {mat: i for i, mat in enumerate(materials)}
    palette = np.round(model.mat_rgba[materials, :3] * 255).astype(np.uint8)
    links: dict[str, LinkMesh] = {}
    collision: list[CollisionFit] = []
    for body in range(model.nbody):
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
        for index, g in enumerate(g for g in geoms if model.geom_group[g] == COLLISION_GROUP):
            collision.append(
                CollisionFit(
                    model.body(body).name,
                    index,
                    int(model.geom_type[g]),
                    model.geom_size[g].copy(),
                    model.geom_pos[g].copy(),
                    model.geom_quat[g].copy(),
                )
            )
        parts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        for g in geoms:
            if model.geom_group[g] == VISUAL_GROUP and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                parts.setdefault(int(model.geom_matid[g]), []).append(_geom_in_body(model, g))
        if not parts:
            continue
        total = sum(len(f) for group in parts.values() for _, f in group)
        verts, faces, uvs, offset = [], [], [], 0
        for mat, group in parts.items():
            # Parts of one material merge into one piece; its face budget is its share of the link.
            vert = np.concatenate([v for v, _ in group])
            starts = np.cumsum([0] + [len(v) for v, _ in group[:-1]])
            face = np.concatenate([f + s for (_, f), s in zip(group, starts, strict=True)])
            vert, face = _simplify(vert, face, round(faces_per_link * len(face) / total))
            if not len(face):
                continue
            u = (texel[mat] + 0.5) / len(materials)
            verts.append(vert)
            faces.append(face + offset)
            uvs.append(np.tile(np.array([u, 0.5], np.float32), (len(vert), 1)))
            offset += len(vert)
        links[model.body(body).name] = LinkMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(uvs))
    return LeanArm(links, palette, collision)


def _cache_key(model_id: str, faces_per_link: int) -> str:
    settings = {
        "v": RENDER_MESH_VERSION,
        "model": model_id,
        "faces": faces_per_link,
        "min": MIN_FACES_PER_PIECE,
        "piece": MIN_PIECE_M,
    }
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _save(lean: LeanArm, path: pathlib.Path) -> None:
    arrays: dict[str, np.ndarray] = {"palette": lean.palette}
    for name, link in lean.links.items():
        arrays[f"link/{name}/vert"] = link.vert
        arrays[f"link/{name}/face"] = link.face
        arrays[f"link/{name}/texcoord"] = link.texcoord
    for i, fit in enumerate(lean.collision):
        arrays[f"collision/{i}/meta"] = np.array([fit.body, str(fit.index), str(fit.type)])
        arrays[f"collision/{i}/size"] = fit.size
        arrays[f"collision/{i}/pos"] = fit.pos
        arrays[f"collision/{i}/quat"] = fit.quat
    arrays["checksum"] = np.array(_checksum(arrays))
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _checksum(arrays) -> str:
    """sha256 over every array's name, dtype, shape and bytes (the entry's own content)."""
    h = hashlib.sha256()
    for key in sorted(k for k in arrays if k != "checksum"):
        a = np.asarray(arrays[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _load(path: pathlib.Path) -> LeanArm:
    with np.load(path, allow_pickle=False) as z:
        if "checksum" not in z.files or str(z["checksum"]) != _checksum({k: z[k] for k in z.files}):
            raise ValueError(f"{path}: its content does not match its checksum")
        names = sorted({k.split("/")[1] for k in z.files if k.startswith("link/")})
        links = {n: LinkMesh(z[f"link/{n}/vert"], z[f"link/{n}/face"], z[f"link/{n}/texcoord"]) for n in names}
        count = len({k.split("/")[1] for k in z.files if k.startswith("collision/")})
        collision = []
        for i in range(count):
            body, index, gtype = z[f"collision/{i}/meta"]
            collision.append(
                CollisionFit(
                    str(body),
                    int(index),
                    int(gtype),
                    z[f"collision/{i}/size"],
                    z[f"collision/{i}/pos"],
                    z[f"collision/{i}/quat"],
                )
            )
        return LeanArm(links, z["palette"], collision)


def lean_arm(full_spec: mujoco.MjSpec, model_id: str, faces_per_link: int = FACES_PER_LINK) -> LeanArm:
    """The cached lean arm for this Menagerie model, built from `full_spec` on first use."""
    try:
        path = cache_dir() / "render_meshes" / f"piper-{_cache_key(model_id, faces_per_link)}.npz"
    except OSError as e:  # the cache folder cannot be made: build in memory
        warnings.warn(f"no render-mesh cache ({e}); set STAIR_BENCH_CACHE to a writable folder", stacklevel=2)
        return build_lean_arm(full_spec.copy().compile(), faces_per_link)
    if path.is_file():
        try:
            return _load(path)
        except Exception:
            with contextlib.suppress(OSError):
                path.unlink()
    lean = build_lean_arm(full_spec.copy().compile(), faces_per_link)
    try:
        atomic_write(path, lambda tmp: _save(lean, tmp))
    except OSError as e:  # a read-only or full cache: work from memory, rebuild next time
        warnings.warn(f"render-mesh cache not written ({e}); set STAIR_BENCH_CACHE to a writable folder",
                      stacklevel=2)  # fmt: skip
    return lean


def apply_lean_arm(spec: mujoco.MjSpec, lean: LeanArm) -> None:
    """Replace a single-arm spec's visual meshes and mesh-fitted collision geoms in place."""
    fits = {(c.body, c.index): c for c in lean.collision}
    for body in spec.bodies:
        collision_index = 0
        for geom in list(body.geoms):
            if geom.group == VISUAL_GROUP:
                spec.delete(geom)
            elif geom.group == COLLISION_GROUP:
                fit = fits[(body.name, collision_index)]
                collision_index += 1
                geom.meshname = ""
                geom.type = mujoco.mjtGeom(fit.type)
                geom.size = fit.size
                geom.pos = fit.pos
                geom.quat = fit.quat
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    tex = spec.add_texture(
        name=PALETTE_TEXTURE,
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=len(lean.palette),
        height=1,
        nchannel=3,
    )
    tex.data = lean.palette.tobytes()
    mat = spec.add_material(name=PALETTE_MATERIAL, specular=0.3, shininess=0.3)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = PALETTE_TEXTURE
    for name, link in lean.links.items():
        mesh = spec.add_mesh(name=f"{name}_render", inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
        mesh.uservert = link.vert.ravel().tolist()
        mesh.userface = link.face.ravel().tolist()
        mesh.usertexcoord = link.texcoord.ravel().tolist()
        mesh.userfacetexcoord = link.face.ravel().tolist()
        spec.body(name).add_geom(
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh.name,
            material=PALETTE_MATERIAL,
            group=VISUAL_GROUP,
            contype=0,
            conaffinity=0,
            density=0,
        )
