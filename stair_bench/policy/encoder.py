"""The observation encoders (the paper's VLM slot): an observation + proprioception + the
task's instruction -> a sequence of tokens. `ObservationEncoder` reads camera images (the image
track), `StateEncoder` the privileged state (the state track); `make_encoder` picks by the
model config, and everything after the tokens is the same on both tracks.

Small and trained from scratch so that it runs on a CPU: per camera a strided CNN with
GroupNorm whose last feature map is cut into spatial tokens; a linear token for the joint
state; an embedding of the instruction (one per task: the benchmark's instructions are fixed
strings). A bigger pretrained backbone can replace it on a GPU as long as it returns
(B, N, dim) tokens.
"""

from __future__ import annotations

import torch
from torch import nn

from stair_bench.geometry import POSE_SLOT


def conv_block(c_in: int, c_out: int, stride: int = 2) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1),
        nn.GroupNorm(min(8, c_out), c_out),
        nn.SiLU(),
    )


class CameraCNN(nn.Module):
    """(B, 3, H, W) uint8 or float -> (B, grid*grid, dim) tokens."""

    def __init__(self, dim: int = 128, width: int = 32, grid: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(
            conv_block(3, width),
            conv_block(width, width),
            conv_block(width, 2 * width),
            conv_block(2 * width, 2 * width),
            nn.AdaptiveAvgPool2d(grid),
        )
        self.proj = nn.Linear(2 * width, dim)
        self.pos = nn.Parameter(torch.zeros(grid * grid, dim))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images
        feats = self.net(x * 2.0 - 1.0)  # (B, C, g, g)
        tokens = feats.flatten(2).transpose(1, 2)  # (B, g*g, C)
        return self.proj(tokens) + self.pos


class ObservationEncoder(nn.Module):
    """Images of `n_cameras` views, proprioception and a task id -> (B, N, dim) tokens.

    Images come channel-last from the dataset, (B, cams, H, W, 3) uint8; they are permuted
    here, per batch."""

    def __init__(
        self,
        n_cameras: int = 3,
        n_tasks: int = 8,
        proprio_dim: int = 14,
        dim: int = 128,
        width: int = 32,
        grid: int = 4,
    ) -> None:
        super().__init__()
        self.cameras = nn.ModuleList(CameraCNN(dim, width, grid) for _ in range(n_cameras))
        self.camera_embed = nn.Parameter(torch.zeros(n_cameras, 1, dim))
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.instruction = nn.Embedding(n_tasks, dim)
        self.norm = nn.LayerNorm(dim)
        self.dim = dim

    @property
    def n_tokens(self) -> int:
        return sum(c.pos.shape[0] for c in self.cameras) + 2

    def forward(self, batch: dict[str, torch.Tensor], proprio: torch.Tensor) -> torch.Tensor:
        """Tokens of `batch["images"]` and `batch["task"]`, with the normalised `proprio`."""
        x, task = batch["images"].permute(0, 1, 4, 2, 3), batch["task"]  # (B, cams, 3, H, W)
        tokens = [cnn(x[:, i]) + self.camera_embed[i] for i, cnn in enumerate(self.cameras)]
        tokens.append(self.proprio(proprio).unsqueeze(1))
        tokens.append(self.instruction(task).unsqueeze(1))
        return self.norm(torch.cat(tokens, dim=1))


def pad_state(state: torch.Tensor, slots: int) -> torch.Tensor:
    """(B, 9 k) states of a task with k slots -> (B, 9 slots), zero-padded."""
    width = POSE_SLOT * slots
    if state.shape[-1] > width:
        raise ValueError(f"a state of {state.shape[-1]} numbers does not fit {slots} slots of {POSE_SLOT}")
    return torch.nn.functional.pad(state.float(), (0, width - state.shape[-1]))


STATE_STD_FLOOR = 1e-2  # metres, radians and rotation-matrix entries: a centimetre of drift is 1 std


class StateEncoder(nn.Module):
    """The privileged state (the env's `state`: slots of 9 numbers, padded to `slots`) +
    proprioception + a task id -> one token per slot (an MLP per slot position: its meaning is
    the task's, which the instruction token names), one for the joints, one for the task, and
    one *scene* token: an MLP over every slot, the joints and the task (one-hot: what a slot
    holds is the task's) together.

    The scene token is there because alignment is relational (the cap's pose relative to the
    pen, the TCP's relative to the bowl): per-slot tokens leave every relation to the layers
    after them, and at the state profile's width those did not find them (a plain MLP on the
    concatenated state succeeded on 20/20 stack_bowls seeds where the per-slot encoder alone
    gave 0/20). States are standardised per number with statistics fitted on the training
    data (`fit`)."""

    def __init__(self, slots: int = 8, n_tasks: int = 8, proprio_dim: int = 14, dim: int = 128) -> None:
        super().__init__()
        self.slots = slots
        self.register_buffer("mean", torch.zeros(slots * POSE_SLOT))
        self.register_buffer("std", torch.ones(slots * POSE_SLOT))
        self.slot_mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(POSE_SLOT, dim), nn.SiLU(), nn.Linear(dim, dim)) for _ in range(slots)
        )
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        width = slots * POSE_SLOT + proprio_dim + n_tasks  # + the task, one-hot: a slot means the task's object
        self.scene = nn.Sequential(
            nn.Linear(width, 4 * dim), nn.SiLU(), nn.Linear(4 * dim, 4 * dim), nn.SiLU(), nn.Linear(4 * dim, dim)
        )
        self.instruction = nn.Embedding(n_tasks, dim)
        self.norm = nn.LayerNorm(dim)
        self.dim = dim

    @property
    def n_tokens(self) -> int:
        return self.slots + 3

    def fit(self, states: torch.Tensor) -> None:
        flat = pad_state(states.reshape(-1, states.shape[-1]), self.slots)
        self.mean.copy_(flat.mean(0))
        # a number constant in the data (a task's padding, an idle arm) gets the floor's std: its
        # input stays constant for the tasks that hold it so, and a centimetre of drift is 1 std
        self.std.copy_(flat.std(0).clamp(min=STATE_STD_FLOOR))

    def forward(self, batch: dict[str, torch.Tensor], proprio: torch.Tensor) -> torch.Tensor:
        x = ((pad_state(batch["state"], self.slots) - self.mean) / self.std).view(-1, self.slots, POSE_SLOT)
        tokens = [mlp(x[:, i]) for i, mlp in enumerate(self.slot_mlps)]
        task = nn.functional.one_hot(batch["task"], self.instruction.num_embeddings).to(x.dtype)
        scene = self.scene(torch.cat([x.flatten(1), proprio, task], dim=-1))
        tokens += [self.proprio(proprio), scene, self.instruction(batch["task"])]
        return self.norm(torch.stack(tokens, dim=1))


def make_encoder(cfg) -> nn.Module:
    """The observation encoder of a model config's track."""
    if cfg.observation == "state":
        return StateEncoder(cfg.state_slots, cfg.n_tasks, cfg.action_dim, cfg.dim)
    return ObservationEncoder(cfg.n_cameras, cfg.n_tasks, cfg.action_dim, cfg.dim, cfg.cnn_width, cfg.grid)
