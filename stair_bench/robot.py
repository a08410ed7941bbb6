"""The dual-arm AgileX PiPER from MuJoCo Menagerie: loading, assembly on a table, names to ids.

`build_platform_spec` attaches Menagerie's `agilex_piper` twice (prefixes `left/`, `right/`)
to a table, adds a tool-centre site per arm, the primary camera and one wrist camera per arm,
and returns an editable MjSpec that a task extends with its objects. `DualArm` resolves the
names of a compiled model to ids once, so stepping code never looks names up.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import sys
from typing import Any, Literal

import mujoco
import numpy as np

from stair_bench.errors import ConfigError, ModelNotFoundError
from stair_bench.paths import asset_path
from stair_bench.render_meshes import apply_lean_arm, lean_arm

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

MENAGERIE_NAME = "agilex_piper"
CONTROL_HZ = 30  # [Hz] the rate the PiPER takes joint targets at, and the datasets are recorded at
ARM_SIDES: tuple[str, str] = ("left", "right")
ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
GRIPPER_JOINT = "joint7"  # joint8 mirrors it through Menagerie's equality constraint
ACTUATORS_PER_ARM = 7
CAMERAS = ("primary", "left_wrist", "right_wrist")
# The 14-D action / qpos layout: (6 joints + gripper) for the left arm, then the right.
GRIPPER_INDEX = np.array([6, 13])
ARM_JOINT_INDEX = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12])  # the 12 joints IK works on
RenderQuality = Literal["fast", "full"]


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    name: str
    parent: str  # body the camera is fixed to ("world" for the primary camera)
    pos: tuple[float, float, float]
    lookat: tuple[float, float, float]
    up: tuple[float, float, float]
    fovy_deg: float


@dataclasses.dataclass(frozen=True)
class Platform:
    """The table, the arm mounts and the cameras, as written in assets/platform.toml."""

    table_size: tuple[float, float, float]
    table_center_x: float
    table_rgba: tuple[float, float, float, float]
    arm_base_pos: dict[str, tuple[float, float, float]]
    tcp_pos: tuple[float, float, float]
    cameras: tuple[CameraSpec, ...]
    gripper_kp: float
    gripper_kv: float
    gripper_force_limit: float
    finger_damping: float
    arm_kp_scale: float
    scene: dict  # platform.toml [scene]: the floor and walls (visual only)


@functools.lru_cache(maxsize=1)
def load_platform() -> Platform:
    with open(asset_path("platform.toml"), "rb") as f:
        cfg = tomllib.load(f)
    wrist = cfg["cameras"]["wrist"]
    primary = cfg["cameras"]["primary"]
    cameras = [
        CameraSpec(
            "primary",
            "world",
            tuple(primary["pos_m"]),
            tuple(primary["lookat_m"]),
            (0.0, 0.0, 1.0),
            primary["fovy_deg"],
        )
    ]
    for side in ARM_SIDES:
        cameras.append(
            CameraSpec(
                f"{side}_wrist",
                f"{side}/link6",
                tuple(wrist["pos_m"]),
                tuple(wrist["lookat_m"]),
                tuple(wrist["up"]),
                wrist["fovy_deg"],
            )
        )
    return Platform(
        table_size=tuple(cfg["table"]["size_m"]),
        table_center_x=cfg["table"]["center_x_m"],
        table_rgba=tuple(cfg["table"]["rgba"]),
        arm_base_pos={side: tuple(cfg["arms"][side]["base_pos_m"]) for side in ARM_SIDES},
        tcp_pos=tuple(cfg["tcp"]["pos_m"]),
        cameras=tuple(cameras),
        gripper_kp=cfg["gripper"]["kp_n_per_m"],
        gripper_kv=cfg["gripper"]["kv_n_s_per_m"],
        gripper_force_limit=cfg["gripper"]["force_limit_n"],
        finger_damping=cfg["gripper"]["finger_damping_n_s_per_m"],
        arm_kp_scale=cfg["arm_servo"]["kp_scale"],
        scene=dict(cfg["scene"]),
    )


def load_piper_spec() -> mujoco.MjSpec:
    """Menagerie's single PiPER arm as an MjSpec, or a ModelNotFoundError saying how to get it."""
    import mujoco_menagerie

    try:
        return mujoco_menagerie.get(MENAGERIE_NAME).spec("piper")
    except (mujoco_menagerie.MenagerieError, OSError, ValueError) as e:
        raise ModelNotFoundError(
            f"The AgileX PiPER model ({MENAGERIE_NAME!r}) could not be loaded: {e}. "
            "Set MENAGERIE_ROOT to the absolute path of a folder that holds agilex_piper/ "
            "(an offline copy of MuJoCo Menagerie), or connect to the internet so "
            "mujoco-menagerie can download it."
        ) from None


def camera_rig_id(cameras: tuple[str, ...]) -> str:
    """A short hash of everything that shapes these cameras' images besides the simulated state:
    their poses and fields of view, the table's look and the room (platform.toml). Demo files
    record it, so that images from another rig are never mixed into a dataset or a run."""
    platform = load_platform()
    specs = {c.name: dataclasses.asdict(c) for c in platform.cameras if c.name in cameras}
    unknown = sorted(set(cameras) - specs.keys())
    if unknown:
        raise ConfigError(f"unknown cameras {unknown}; the platform has {[c.name for c in platform.cameras]}")
    look = {"version": RIG_VERSION, "cameras": [specs[c] for c in cameras], "scene": platform.scene,
            "table": [platform.table_size, platform.table_center_x, platform.table_rgba],
            "arms": platform.arm_base_pos}  # fmt: skip
    return hashlib.sha256(json.dumps(_floats(look), sort_keys=True).encode()).hexdigest()[:12]


#: Bump when code (not platform.toml) changes what the cameras see: lights, the room's build.
RIG_VERSION = 1


def _floats(x: Any) -> Any:
    """Numbers as floats, sequences as lists: 56 and 56.0 in a TOML file are the same rig."""
    if isinstance(x, dict):
        return {k: _floats(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_floats(v) for v in x]
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else x


@functools.lru_cache(maxsize=1)
def menagerie_model_id() -> str:
    import mujoco_menagerie

    return mujoco_menagerie.get(MENAGERIE_NAME).oid


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> list[float]:
    """MuJoCo camera `xyaxes` for a camera at `pos` looking at `target` (it looks along -z)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, up)
    if np.linalg.norm(x) < 1e-9:
        raise ConfigError(f"camera up vector {list(up)} is parallel to its viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return [*x, *y]


def _arm_spec(quality: RenderQuality) -> mujoco.MjSpec:
    spec = load_piper_spec()
    if quality == "fast":
        apply_lean_arm(spec, lean_arm(spec, menagerie_model_id()))
    elif quality != "full":
        raise ConfigError(f"render_quality must be 'fast' or 'full', got {quality!r}")
    _set_gripper_servo(spec, load_platform())
    _set_arm_servos(spec, load_platform())
    return spec


def _set_arm_servos(spec: mujoco.MjSpec, platform: Platform) -> None:
    """Scale Menagerie's joint servo gains (kp by kp_scale, kv by its square root, so the
    damping ratio stays): see platform.toml [arm_servo] for why."""
    for joint in ARM_JOINTS:
        act = spec.actuator(joint)
        kp = act.gainprm[0] * platform.arm_kp_scale
        kv = -act.biasprm[2] * np.sqrt(platform.arm_kp_scale)
        act.gainprm[0] = kp
        act.biasprm[:3] = [0.0, -kp, -kv]


def _set_gripper_servo(spec: mujoco.MjSpec, platform: Platform) -> None:
    """Servo force = kp (target - q) - kv qdot, clipped to +-force limit; damped fingers (platform.toml)."""
    for joint in (GRIPPER_JOINT, "joint8"):
        spec.joint(joint).damping = [platform.finger_damping, 0.0, 0.0]
    act = spec.actuator("gripper")
    kp, kv = platform.gripper_kp, platform.gripper_kv
    act.gainprm[0] = kp
    act.biasprm[:3] = [0.0, -kp, -kv]
    act.forcerange = [-platform.gripper_force_limit, platform.gripper_force_limit]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    # Menagerie couples the fingers (joint8 = -joint7) with a default-soft equality: under a
    # 5 N squeeze it yields by ~1.8 mm, the fingers drift off-centre together and a held part
    # slides and turns in the grip. The real gripper's linkage is rigid: make the coupling stiff.
    for eq in spec.equalities:
        eq.solref = [0.004, 1.0]
        eq.solimp = [0.99, 0.999, 0.0005, 0.5, 2.0]


def build_platform_spec(render_quality: RenderQuality = "fast", timestep: float = 0.002) -> mujoco.MjSpec:
    """Table, two PiPER arms, TCP sites and cameras, ready for a task to add its objects."""
    platform = load_platform()
    spec = mujoco.MjSpec()
    spec.modelname = "stair_bench"
    arm = _arm_spec(render_quality)
    # Physics options as Menagerie sets them for the PiPER; attaching does not copy them.
    spec.option.integrator = arm.option.integrator
    spec.option.cone = arm.option.cone
    spec.option.impratio = arm.option.impratio
    spec.option.timestep = timestep
    spec.compiler.degree = False
    add_stage(spec, platform)
    world = spec.worldbody
    for side in ARM_SIDES:
        frame = world.add_frame(pos=list(platform.arm_base_pos[side]))
        child = arm if side == ARM_SIDES[0] else _arm_spec(render_quality)
        frame.attach_body(child.body("base_link"), f"{side}/", "")
        spec.body(f"{side}/link6").add_site(
            name=f"{side}/tcp", pos=list(platform.tcp_pos), size=[0.004, 0, 0], rgba=[1, 0.2, 0.2, 0.8], group=4
        )
    for cam in platform.cameras:
        if cam.parent != "world":  # the primary camera comes with the stage
            _add_camera(spec.body(cam.parent), cam)
    return spec


def _add_camera(parent: mujoco.MjsBody, cam: CameraSpec) -> None:
    parent.add_camera(
        name=cam.name, pos=list(cam.pos), xyaxes=look_at_xyaxes(cam.pos, cam.lookat, cam.up), fovy=cam.fovy_deg
    )


# Sliding, torsional and rolling friction of the table top, and of the floor beneath it.
TABLE_FRICTION = [0.8, 0.005, 0.0001]


def add_stage(spec: mujoco.MjSpec, platform: Platform) -> None:
    """The table, lights and render settings: the scene before any robot or object."""
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    spec.visual.quality.shadowsize = 2048
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    world = spec.worldbody
    world.add_light(name="top", pos=[0.3, 0.0, 1.6], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6], castshadow=True)
    sx, sy, sz = platform.table_size
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[sx / 2, sy / 2, sz / 2],
        pos=[platform.table_center_x, 0.0, -sz / 2],
        rgba=list(platform.table_rgba),
        friction=TABLE_FRICTION,
    )
    _add_room(spec, platform)
    _add_camera(world, next(c for c in platform.cameras if c.parent == "world"))


# A plane is drawn as a grid of quads at this spacing [m]: 5 cm put 25,600 quads in each of the
# room's planes and halved llvmpipe's frame rate; 1 m draws 64.
PLANE_GRID_M = 1.0


def _checker(spec: mujoco.MjSpec, name: str, rgb: list, size: float) -> str:
    """A checkered material with squares of `size` [m] on whatever it covers."""
    spec.add_texture(
        name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=rgb[0], rgb2=rgb[1], width=64, height=64,
    )  # fmt: skip
    # texuniform: texrepeat counts repetitions per metre; a checker texture holds 2 x 2 squares
    mat = spec.add_material(name=name, texrepeat=[1 / (2 * size)] * 2, texuniform=True)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    return name


def _add_room(spec: mujoco.MjSpec, platform: Platform) -> None:
    """Floor and walls (platform.toml [scene]), so that no camera view is mostly black. The walls
    are visual only. The floor collides, so that an object knocked off the table lands rather
    than falling without end (its trial's final pose error then meant nothing); nothing on the
    table reaches it, so an episode that keeps its objects on the table is the same step for step."""
    room = platform.scene
    world, floor_z = spec.worldbody, -platform.table_size[2]
    visual = {"contype": 0, "conaffinity": 0, "group": 1}
    half = (4.0, 4.0)
    world.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[*half, PLANE_GRID_M], pos=[0.4, 0.0, floor_z],
        material=_checker(spec, "floor", room["floor_rgb"], room["floor_checker_m"]), group=1,
        friction=TABLE_FRICTION,
    )  # fmt: skip
    h = room["wall_height_m"] / 2
    wall = _checker(spec, "wall", room["wall_rgb"], room["wall_checker_m"])
    for name, x, normal in (("back_wall", room["back_wall_x_m"], 1.0), ("far_wall", room["far_wall_x_m"], -1.0)):
        # A plane faces its local +z: turn it to face the workspace (normal along +-x).
        world.add_geom(
            name=name, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[h, half[1], PLANE_GRID_M], pos=[x, 0.0, floor_z + h],
            zaxis=[normal, 0.0, 0.0], material=wall, **visual,
        )  # fmt: skip


class DualArm:
    """Ids of the two arms in a compiled model, resolved once from their names."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.actuator_ids = np.array(
            [model.actuator(f"{side}/{name}").id for side in ARM_SIDES for name in (*ARM_JOINTS, "gripper")]
        )
        joints = [f"{side}/{name}" for side in ARM_SIDES for name in (*ARM_JOINTS, GRIPPER_JOINT)]
        self.qpos_adr = np.array([model.jnt_qposadr[model.joint(j).id] for j in joints])
        self.qvel_adr = np.array([model.jnt_dofadr[model.joint(j).id] for j in joints])
        self.tcp_site = {side: model.site(f"{side}/tcp").id for side in ARM_SIDES}
        self.gripper_qpos_adr = np.array([model.jnt_qposadr[model.joint(f"{s}/{GRIPPER_JOINT}").id] for s in ARM_SIDES])
        self.ctrl_low = model.actuator_ctrlrange[self.actuator_ids, 0].copy()
        self.ctrl_high = model.actuator_ctrlrange[self.actuator_ids, 1].copy()
        # Bodies of each arm (base to fingers), for contact and camera-visibility checks.
        self.bodies = {
            side: [b for b in range(model.nbody) if model.body(b).name.startswith(f"{side}/")] for side in ARM_SIDES
        }
        self.finger_bodies = {
            side: [model.body(f"{side}/link7").id, model.body(f"{side}/link8").id] for side in ARM_SIDES
        }
        self.home_ctrl = np.concatenate([home_ctrl(), home_ctrl()])

    def qpos(self, data: mujoco.MjData) -> np.ndarray:
        """The 14 actuated coordinates (6 joints + finger slide per arm), in the action's units."""
        return data.qpos[self.qpos_adr]

    def gripper_width(self, data: mujoco.MjData) -> np.ndarray:
        """Distance between the fingers of each arm [m] (each finger slides 0..35 mm)."""
        return 2.0 * data.qpos[self.gripper_qpos_adr]

    def tcp_pose(self, data: mujoco.MjData, side: str) -> tuple[np.ndarray, np.ndarray]:
        """World position [m] and rotation matrix (3x3) of one arm's tool centre point."""
        site = self.tcp_site[side]
        return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()


def arm_joints(action: np.ndarray) -> np.ndarray:
    """The 12 arm joint angles of a 14-D action (grippers dropped), as IK takes them."""
    return np.asarray(action)[ARM_JOINT_INDEX]


def with_arm_joints(action: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """A copy of a 14-D action with its 12 arm joints replaced (grippers kept)."""
    out = np.array(action, float)
    out[ARM_JOINT_INDEX] = joints
    return out


def home_ctrl() -> np.ndarray:
    """Menagerie's 'home' posture of one arm (7 actuator targets); both arms start there."""
    return np.array(_home_ctrl())


@functools.lru_cache(maxsize=1)
def _home_ctrl() -> tuple[float, ...]:
    spec = load_piper_spec()  # keep the spec alive while its vector is copied out
    return tuple(spec.key("home").ctrl)
