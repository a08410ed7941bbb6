"""Profiles: how big a study is (data, model width, training budget, evaluation).

A run is (policy preset, data condition, profile). The profile fixes the data (demos per task,
image size), the model width, the training budget and the evaluation; the preset
(`policy/registry.py`) fixes the model kind, its options and the data curation. Changing one
never changes the other. A run records its profile's contents, not its name, so a later edit
of this table never changes what an old run is evaluated with.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from stair_bench.errors import ConfigError, UnknownNameError
from stair_bench.policy.base import Budget
from stair_bench.robot import CAMERAS


@dataclasses.dataclass(frozen=True)
class Profile:
    name: str
    episodes: int  # demos per task and style
    image_size: int
    steps: int  # training steps
    batch_size: int
    lr: float
    trials: int  # evaluation rollouts per task
    max_steps: int | None  # cap on the evaluation horizon (None: the task's own)
    model: dict = dataclasses.field(default_factory=dict)  # ModelConfig overrides
    checkpoint_every: int = 500
    pretrain_steps: int = 500  # a policy's pre-training before the main loop (STAIR's small video VAE)
    pretrain_batch: int = 16
    obs_mode: str = "rgb"  # the track: "rgb" (policies see camera images) or "state" (the privileged state)
    # one policy per task, each trained for `steps`, instead of one policy on the six tasks' mixture
    per_task: bool = False
    data_folder: str = ""  # demos under DATA_DIR/<this>/ ("": the profile's name); profiles may share data
    cameras: tuple[str, ...] = CAMERAS  # recorded with the demos (on the state track: video for STAIR's clips)

    def __post_init__(self) -> None:
        if self.obs_mode not in ("rgb", "state"):
            raise ConfigError(f"profile {self.name!r}: obs_mode must be 'rgb' or 'state', got {self.obs_mode!r}")

    @property
    def data_name(self) -> str:
        return self.data_folder or self.name

    @property
    def budget(self) -> Budget:
        return Budget(self.steps, self.batch_size, self.lr, self.pretrain_steps, self.pretrain_batch)

    @property
    def observation(self) -> dict[str, Any]:
        """The observation track a run of this profile trains and is evaluated on, and the
        images its demos record."""
        return {"mode": self.obs_mode, "image_size": self.image_size, "cameras": list(self.cameras)}


PROFILES: dict[str, Profile] = {
    # Seconds to a few minutes on 2 cores: plumbing only (CI and tests).
    "smoke": Profile(
        "smoke", episodes=1, image_size=32, steps=20, batch_size=8, lr=3e-4, trials=1, max_steps=40,
        model={"dim": 32, "cnn_width": 8, "queries": 4, "query_layers": 1, "expert_layers": 1, "horizon": 8,
               "flow_steps": 4},
        checkpoint_every=10, pretrain_steps=3,
    ),
    # The state track's plumbing, like smoke (CI and tests).
    "smoke-state": Profile(
        "smoke-state", episodes=1, image_size=32, steps=20, batch_size=8, lr=3e-4, trials=1, max_steps=40,
        model={"dim": 32, "queries": 4, "query_layers": 1, "expert_layers": 1, "horizon": 8, "flow_steps": 4},
        checkpoint_every=10, pretrain_steps=3, obs_mode="state", cameras=("primary",),
    ),
    # The most informative image study a 2-core machine finishes in about an hour per row.
    "cpu": Profile(
        "cpu", episodes=10, image_size=64, steps=6000, batch_size=32, lr=3e-4, trials=5, max_steps=None,
        model={"dim": 128, "cnn_width": 32, "expert_layers": 4, "horizon": 16, "vae_base_dim": 8, "video_size": 32},
        pretrain_steps=300, pretrain_batch=16,
    ),
    # The state track on 2 cores: policies see the privileged state (STAIR's clips stay video,
    # the primary camera at 32 px); about 45 minutes per row, training plus evaluation. One
    # policy per task (a deviation from the paper's mixture, docs/findings.md): at this width the mixture
    # of six tasks learned far less than one task on the same steps per task (stack_bowls: 6/50
    # after 15000 mixed steps, 16/20 after 2500 of its own). The peak lr is high for a
    # transformer (2e-3; gradients clipped at 1): on stack_bowls alone, 2500 steps at 5e-4 left
    # bc at 0/20 and 5000 at 1/20, while 2e-3 gave 19/20 and 20/20 (baseline: 16/20 at 2500
    # steps, against 11/20 at 5000 steps of 5e-4). Chunks are absolute joint targets here
    # (`relative_actions` off; the cpu profile keeps offsets): offsets from q_t carry no pull
    # back to the demos' path, and a closed-loop drift of the wrist compounded until the arm
    # reached past the brick on stack_lego (0/50 relative, 2/20 absolute; stack_bowls 35/50 and
    # 20/20, insert_pen_cap 3/50 and 3/20; docs/policies.md, "Actions").
    "state": Profile(
        "state", episodes=50, image_size=32, steps=2500, batch_size=256, lr=2e-3, trials=50, max_steps=None,
        model={"dim": 64, "expert_layers": 3, "query_layers": 1, "horizon": 16, "vae_base_dim": 8,
               "relative_actions": False},
        checkpoint_every=500, pretrain_steps=300, pretrain_batch=16, obs_mode="state", cameras=("primary",),
        per_task=True,
    ),
    # The paper's setting on the state track: one policy on the six tasks' mixture, the same
    # total steps as `state` (6 x 2500).
    "state-mixture": Profile(
        "state-mixture", episodes=50, image_size=32, steps=15000, batch_size=256, lr=2e-3, trials=50,
        max_steps=None, model={"dim": 64, "expert_layers": 3, "query_layers": 1, "horizon": 16, "vae_base_dim": 8,
                               "relative_actions": False},
        checkpoint_every=1000, pretrain_steps=300, pretrain_batch=16, obs_mode="state", cameras=("primary",),
        data_folder="state",
    ),
    # The paper's protocol: 100 demos per task, 15 trials per task; for a GPU.
    "paper": Profile(
        "paper", episodes=100, image_size=128, steps=30000, batch_size=64, lr=1e-4, trials=15, max_steps=None,
        model={"dim": 256, "cnn_width": 64, "expert_layers": 6, "horizon": 16},
        checkpoint_every=2000, pretrain_steps=5000, pretrain_batch=32,
    ),
}  # fmt: skip


#: what one cell of a profile asks of a cluster beyond its threads (Ray's num_gpus), and the
#: device it trains on by default: the paper profile is for a GPU, every other one for a CPU
GPU_PROFILES = ("paper",)


def default_device(profile: str) -> str:
    return "cuda" if profile.split("-steps")[0] in GPU_PROFILES else "cpu"


def get_profile(name: str) -> Profile:
    """A named profile, or `<profile>-steps<N>`: that profile trained for N steps on the same
    demos (a training-budget probe, e.g. for data whose demos are longer; a profile of its own
    in the report, so its rows never pool with the base profile's)."""
    base, sep, steps = name.rpartition("-steps")
    if sep and base in PROFILES and steps.isdigit() and int(steps) > 0:
        prof = PROFILES[base]
        return dataclasses.replace(prof, name=name, steps=int(steps), data_folder=prof.data_name)
    if name not in PROFILES:
        raise UnknownNameError("profile", name, PROFILES)
    return PROFILES[name]


def profile_from_dict(d: dict[str, Any], where: str) -> Profile:
    """A profile as a run recorded it."""
    try:
        return Profile(**{**d, "cameras": tuple(d.get("cameras", CAMERAS))})
    except TypeError as e:
        raise ConfigError(f"{where}: its profile does not fit this stair-bench ({e}); retrain the run") from None
