"""STAIR's dynamic feature on a synthetic problem where the future decides the chunk.

A point moves left or right (direction d). The present observation carries only a noisy cue of
d (right 95% of the time); the clip across the chunk shows the motion itself. A STAIR that does
what paper Sec. 3.5 says must (Stage I) lean on the clip's condition: the chunk is much worse
under another sample's condition than under its own; and (Stage II) recover part of it from the
observation: the chunk under the query module's predicted condition is closer to the true one's
than to the shuffled one's. A collapsed feature (the same condition for every clip) fails both.
"""

from __future__ import annotations

import pytest
import torch

from stair_bench.policy.base import ModelConfig
from stair_bench.policy.stair import StairConfig, StairPolicy

H, T, SIZE = 8, 5, 16


def _problem(n: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    d = torch.randint(0, 2, (n,), generator=g).float() * 2 - 1
    cue = torch.where(torch.rand(n, generator=g) < 0.95, d, -d)
    state = torch.zeros(n, 9)
    state[:, 0] = cue
    state[:, 1:] = 0.1 * torch.randn(n, 8, generator=g)  # nuisance
    steps = torch.arange(H, dtype=torch.float32)
    actions = (0.05 * d[:, None] * (steps + 1))[:, :, None].expand(n, H, 14).contiguous()
    offsets = torch.tensor(StairConfig().clip_offsets[:T], dtype=torch.float32)
    position = d[:, None] * offsets / offsets.max()  # (n, T): 0 at the present, +-1 at the end
    state_clip = torch.zeros(n, T, 9 + 14)
    state_clip[:, :, 0] = position
    clip = torch.zeros(n, T, 1, SIZE, SIZE, 3, dtype=torch.uint8)
    cols = (SIZE // 2 - 2 + torch.round(position * 5)).long()  # a 4 px bright square moving sideways
    for i in range(n):
        for k in range(T):
            c = int(cols[i, k])
            clip[i, k, 0, 6:10, c : c + 4] = 255
    return {
        "state": state,
        "qpos": torch.zeros(n, 14),
        "actions": actions,
        "action_mask": torch.ones(n, H, dtype=torch.bool),
        "task": torch.zeros(n, dtype=torch.long),
        "state_clip": state_clip,
        "clip": clip,
    }


def _error(chunk: torch.Tensor, target: torch.Tensor) -> float:
    return float((chunk - target).abs().mean())


@pytest.mark.parametrize("source", ["state", "video"])
def test_stage_one_uses_the_clip_and_stage_two_recovers_part_of_it(source):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = ModelConfig(
        n_tasks=1, horizon=H, dim=32, queries=4, query_layers=1, expert_layers=1, flow_steps=4,
        observation="state", state_slots=1, vae_base_dim=8,
    )  # fmt: skip
    policy = StairPolicy(cfg, StairConfig(clip_source=source))
    policy.noise = torch.Generator().manual_seed(1)
    fit = _problem(512, g)
    policy.fit_statistics({"chunks": fit["actions"], "qpos": fit["qpos"], "state": fit["state"]})
    if source == "video":  # as `prepare` does with the cached latents (the VAE stays at its init)
        with torch.no_grad():
            policy.latent_norm.fit(policy.video.encode(fit["clip"][:, :, 0]))
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=3e-3)
    test = _problem(256, torch.Generator().manual_seed(99))

    def train(steps: int) -> None:
        for _ in range(steps):
            loss = policy.loss(_problem(64, g))
            opt.zero_grad()
            loss.backward()
            opt.step()

    def diagnose() -> dict[str, float]:
        return policy.diagnose(test, lambda c: _error(c, test["actions"]), lambda: torch.Generator().manual_seed(5))

    train(250)
    stage_one = diagnose()
    assert stage_one["shuffled_error"] >= 1.5 * stage_one["true_error"], stage_one
    assert stage_one["spread"] < 0.8, stage_one  # left and right clips give different conditions
    policy.start_stage_two()
    train(250)
    final = diagnose()
    assert final["shuffled_error"] >= 1.5 * final["true_error"], final  # the expert still uses it
    midpoint = (final["true_error"] + final["shuffled_error"]) / 2
    assert final["predicted_error"] < midpoint, final


def test_latent_statistics_travel_with_the_checkpoint():
    """The standardiser is sized by its fit; a fresh model loads the fitted statistics (as
    `probe` and `eval` rebuild a run) and standardises the same way."""
    cfg = ModelConfig(n_tasks=1, horizon=H, dim=32, queries=4, query_layers=1, expert_layers=1, vae_base_dim=8)
    torch.manual_seed(0)
    trained = StairPolicy(cfg)
    latents = 3 + 2 * torch.randn(40, 8, 3, 4, 4)
    latents[:, 0] = 5.0  # an element constant over the data is not blown up
    trained.latent_norm.fit(latents)
    x = trained.latent_norm(latents)
    assert x[:, 1:].mean().abs() < 0.05 and (x[:, 1:].std() - 1).abs() < 0.05 and not x[:, 0].any()
    rebuilt = StairPolicy(cfg)
    assert torch.equal(rebuilt.latent_norm(latents), latents)  # unfitted: passes latents through
    rebuilt.load_state_dict(trained.state_dict())
    assert torch.equal(rebuilt.latent_norm(latents), x)
