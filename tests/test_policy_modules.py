"""The shared model parts: observation encoder, Q-Former, DiT action expert with flow matching."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from stair_bench.policy.action_expert import ActionExpert, FlowMatching
from stair_bench.policy.attention import Attention
from stair_bench.policy.encoder import ObservationEncoder
from stair_bench.policy.query import QFormer


def test_shapes_and_a_finite_loss_that_trains_every_part():
    torch.manual_seed(0)
    enc = ObservationEncoder(n_cameras=3, n_tasks=6, dim=64, width=16)
    qf = QFormer(dim=64, n_queries=8, layers=1)
    expert = ActionExpert(action_dim=14, horizon=8, dim=64, layers=2)
    images = torch.randint(0, 255, (2, 3, 64, 64, 3), dtype=torch.uint8)  # channel-last, as served
    tokens = enc({"images": images, "task": torch.tensor([0, 5])}, torch.randn(2, 14))
    assert tokens.shape == (2, enc.n_tokens, 64) == (2, 3 * 16 + 2, 64)
    cond = qf(tokens)
    assert cond.shape == (2, 8, 64)
    context = torch.cat([tokens, cond], dim=1)
    actions = torch.randn(2, 8, 14)
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[1, 5:] = False
    fm = FlowMatching(steps=4)
    loss = fm.loss(expert, actions, context, mask)
    assert loss.shape == (2,) and torch.isfinite(loss).all()
    # DiT's output and AdaLN gates start at zero: after one step the gradient reaches everything.
    params = [*enc.parameters(), *qf.parameters(), *expert.parameters()]
    opt = torch.optim.SGD(params, lr=0.1)
    loss.mean().backward()
    opt.step()
    opt.zero_grad()
    tokens2 = enc({"images": images, "task": torch.tensor([0, 5])}, torch.randn(2, 14))
    context = torch.cat([tokens2, qf(tokens.detach())], dim=1)
    fm.loss(expert, actions, context, mask).mean().backward()
    for name, module in (("encoder", enc), ("query", qf), ("expert", expert)):
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    chunk = fm.sample(expert, context.detach())
    assert chunk.shape == (2, 8, 14)


def test_attention_is_torchs_multihead_attention_in_a_batch_first_layout():
    """Same parameters, initialisation and state dict as nn.MultiheadAttention (checkpoints load
    either way) and the same outputs bit for bit, for self- and cross-attention, with the
    keys and values projected inline or ahead of time."""
    torch.manual_seed(3)
    ref = torch.nn.MultiheadAttention(32, 4, batch_first=True)
    torch.manual_seed(3)
    att = Attention(32, 4)
    assert ref.state_dict().keys() == att.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(ref.state_dict().values(), att.state_dict().values(), strict=True))
    x, ctx = torch.randn(5, 7, 32), torch.randn(5, 11, 32)
    assert torch.equal(att.attend(x), ref(x, x, x, need_weights=False)[0])
    cross = ref(x, ctx, ctx, need_weights=False)[0]
    assert torch.equal(att.attend(x, ctx), cross) and torch.equal(att.attend(x, kv=att.keys_values(ctx)), cross)
    att.load_state_dict(ref.state_dict())  # and a MultiheadAttention checkpoint loads


def test_sampling_with_the_context_projected_once_is_sampling_without():
    torch.manual_seed(0)
    expert = ActionExpert(action_dim=14, horizon=8, dim=32, layers=2)
    for p in expert.parameters():  # the zero-initialised output and gates would hide any difference
        torch.nn.init.normal_(p, std=0.2)
    ctx, fm = torch.randn(3, 6, 32), FlowMatching(steps=4)
    cached = fm.sample(expert, ctx, torch.Generator().manual_seed(1))
    x = torch.randn(3, 8, 14, generator=torch.Generator().manual_seed(1))
    for k in range(4):  # the plain Euler loop, projecting the context at every step
        x = x + 0.25 * expert(x, torch.full((3,), k * 0.25), ctx)
    assert torch.equal(cached, x) and cached.abs().sum() > 0


def test_flow_matching_recovers_a_bimodal_action_distribution():
    """Context A: actions at +-1 with equal odds (a regressor would answer 0); context B: 0.5."""
    torch.manual_seed(0)
    dim = 32
    expert = ActionExpert(action_dim=2, horizon=4, dim=dim, layers=2)
    contexts = torch.randn(2, 1, dim)
    fm = FlowMatching(steps=20)
    opt = torch.optim.Adam(expert.parameters(), lr=2e-3)

    def batch(n: int):
        which = torch.randint(0, 2, (n,))
        sign = torch.randint(0, 2, (n,)).float() * 2 - 1
        value = torch.where(which == 0, sign, torch.full_like(sign, 0.5))
        return value[:, None, None].expand(n, 4, 2).clone(), contexts[which]

    for _ in range(400):
        a, c = batch(128)
        loss = fm.loss(expert, a, c).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    g = torch.Generator().manual_seed(1)
    a_samples = fm.sample(expert, contexts[[0]].expand(400, -1, -1), generator=g).mean(dim=(1, 2))
    b_samples = fm.sample(expert, contexts[[1]].expand(400, -1, -1), generator=g).mean(dim=(1, 2))
    positive = (a_samples > 0).float().mean()
    assert 0.3 < positive < 0.7  # both modes
    assert (a_samples.abs() - 1).abs().median() < 0.2  # at +-1, not collapsed to the mean
    assert (b_samples - 0.5).abs().median() < 0.1


def _batch(n: int = 3, horizon: int = 8):
    return {
        "images": torch.randint(0, 255, (n, 3, 32, 32, 3), dtype=torch.uint8),
        "qpos": torch.randn(n, 14),
        "actions": torch.randn(n, horizon, 14),
        "action_mask": torch.ones(n, horizon, dtype=torch.bool),
        "task": torch.arange(n) % 6,
    }


def test_policies_give_chunks_in_env_units_and_weighted_losses():
    from stair_bench.policy.models import BCPolicy, ChunkPolicy, ModelConfig, weighted_mean

    torch.manual_seed(0)
    cfg = ModelConfig(n_tasks=6, horizon=8, dim=32, cnn_width=8, queries=4, query_layers=1, expert_layers=1)
    batch = _batch()
    for cls in (ChunkPolicy, BCPolicy):
        policy = cls(cfg)
        policy.action_norm.fit(batch["actions"] * 0.01 + 0.3, batch["qpos"])  # stats of data far from N(0, 1)
        loss = policy.loss(batch)
        assert loss.ndim == 0 and torch.isfinite(loss)
        chunk = policy.act(batch)
        assert chunk.shape == (3, 8, 14)
        if cls is BCPolicy:  # untrained regressor: its output is the de-normalised head
            assert torch.isfinite(chunk).all()
    # Eq. 2 weighting: a sample with weight 0 does not count
    per = torch.tensor([1.0, 3.0, 5.0])
    assert weighted_mean(per, torch.tensor([1.0, 1.0, 0.0])) == 2.0
    assert weighted_mean(per, None) == 3.0
    assert weighted_mean(per, torch.tensor([4.0, 1.0, 1.0])) == torch.tensor((4 + 3 + 5) / 6.0)


def test_stair_stage_two_trains_the_query_and_leaves_the_frozen_pathway_bit_identical():
    from stair_bench.policy.models import ModelConfig
    from stair_bench.policy.stair import StairPolicy

    torch.manual_seed(0)
    cfg = ModelConfig(n_tasks=6, horizon=8, dim=32, cnn_width=8, queries=4, query_layers=1, expert_layers=1)
    policy = StairPolicy(cfg)
    batch = _batch()
    batch["clip"] = torch.randint(0, 255, (3, 5, 3, 32, 32, 3), dtype=torch.uint8)  # (B, offsets, cams, H, W, 3)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    vae_before = {k: v.clone() for k, v in policy.video.state_dict().items()}

    def step():
        loss = policy.loss(batch)
        assert loss.ndim == 0 and torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(2):  # Stage I: the projector learns, the video encoder does not
        step()
    assert all(torch.equal(v, policy.video.state_dict()[k]) for k, v in vae_before.items())
    policy.start_stage_two()
    frozen = [{k: v.clone() for k, v in m.state_dict().items()} for m in policy.frozen_pathway()]
    query_before = {k: v.clone() for k, v in policy.query.state_dict().items()}
    for _ in range(3):
        step()
    for before, module in zip(frozen, policy.frozen_pathway(), strict=True):
        assert all(torch.equal(v, module.state_dict()[k]) for k, v in before.items())
    assert any(not torch.equal(v, policy.query.state_dict()[k]) for k, v in query_before.items())
    chunk = policy.act({k: v for k, v in batch.items() if k != "clip"})  # inference: observation only
    assert chunk.shape == (3, 8, 14)


def test_stair_expert_sees_the_condition_scale_free(monkeypatch):
    """Stage II matches the condition's direction (1 - cosine); a prediction at another scale
    must give the expert the same input, and so the same chunk."""
    from stair_bench.policy.models import ModelConfig
    from stair_bench.policy.stair import StairPolicy

    torch.manual_seed(0)
    cfg = ModelConfig(n_tasks=6, horizon=8, dim=32, cnn_width=8, queries=4, query_layers=1, expert_layers=1)
    policy = StairPolicy(cfg)
    batch = _batch()
    chunk = policy.act(batch, generator=torch.Generator().manual_seed(0))
    forward = policy.query.forward
    monkeypatch.setattr(policy.query, "forward", lambda tokens: 2.5 * forward(tokens))
    scaled = policy.act(batch, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(chunk, scaled, atol=1e-5)
    c = torch.randn(3, 4, 32)
    assert torch.allclose(policy.expert_condition(c).norm(dim=-1), torch.full((3, 4), 32**0.5))


def test_stair_cached_latents_give_the_condition_of_the_clip():
    from stair_bench.policy.models import ModelConfig
    from stair_bench.policy.stair import StairPolicy

    torch.manual_seed(0)
    cfg = ModelConfig(n_tasks=6, horizon=8, dim=32, cnn_width=8, queries=4, query_layers=1, expert_layers=1)
    policy = StairPolicy(cfg)
    clip = torch.randint(0, 255, (2, 5, 3, 32, 32, 3), dtype=torch.uint8)
    direct = policy.dynamic_condition({"clip": clip})
    latent = policy.video.encode(clip[:, :, 0]).to(torch.float16)
    cached = policy.dynamic_condition({"latent": latent})
    assert cached.shape == direct.shape == (2, 4, 32)
    assert torch.allclose(cached, direct, atol=2e-2)


def test_relative_action_codec_round_trips_and_shrinks_the_targets():
    from stair_bench.policy.models import ActionCodec

    torch.manual_seed(0)
    qpos = torch.rand(64, 14) * 2 - 1  # start states spread over the workspace
    chunks = qpos[:, None] + 0.01 * torch.randn(64, 8, 14).cumsum(1)  # small motions from there
    for relative in (True, False):
        codec = ActionCodec(14, relative).fit(chunks, qpos)
        x = codec.encode(chunks, qpos)
        assert x.shape == chunks.shape
        assert torch.allclose(codec.decode(x, qpos), chunks, atol=1e-5)
        assert torch.allclose(x.reshape(-1, 14).std(0), torch.ones(14), atol=0.05)  # standardised
    absolute = ActionCodec(14, relative=False).fit(chunks, qpos).norm.std
    offsets = ActionCodec(14, relative=True).fit(chunks, qpos).norm.std
    assert (offsets < absolute / 10).all()  # what a unit of the network's output means shrinks


def test_temporal_ensemble_weights_the_oldest_prediction_most():
    from stair_bench.harness.evaluate import ENSEMBLE_DECAY, TemporalEnsemble

    ens = TemporalEnsemble()
    ens.add(0, np.zeros((4, 2)))
    assert np.array_equal(ens.action(0), np.zeros(2))
    ens.add(1, np.ones((4, 2)))
    w = np.exp(-ENSEMBLE_DECAY * np.arange(2))
    assert np.allclose(ens.action(1), w[1] / w.sum())  # oldest (0) weighted w[0], newest (1) w[1]
    for step in range(2, 6):
        ens.add(step, np.full((4, 2), float(step)))
    assert {s for s, _ in ens.chunks} == {2, 3, 4, 5}  # chunks that no longer cover the step are dropped
    assert len(ens.chunks) == 4


def test_learning_rate_warms_up_then_decays_to_a_tenth():
    from stair_bench.harness.train import learning_rate

    rates = [learning_rate(s, 1000, 1e-3) for s in range(1000)]
    assert rates[0] < rates[19] == pytest.approx(1e-3)
    assert all(a >= b for a, b in itertools.pairwise(rates[20:]))
    assert rates[-1] == pytest.approx(1e-4, rel=0.01)


@pytest.mark.parametrize("profile", ["cpu", "paper"])
def test_every_builtin_policy_builds_and_steps_at_the_profile_size(profile):
    """The profiles' model sizes are consistent (heads, groups, image size, VAE): a loss and a
    chunk on a batch of 2 at the profile's image size, as a GPU run would start."""
    from stair_bench.harness.config import get_profile
    from stair_bench.policy.base import ModelConfig
    from stair_bench.policy.registry import load_preset

    prof = get_profile(profile)
    cfg = ModelConfig(n_tasks=6, **prof.model)
    size = prof.image_size
    batch = {**_batch(2, cfg.horizon), "images": torch.randint(0, 255, (2, 3, size, size, 3), dtype=torch.uint8)}
    batch["clip"] = torch.randint(0, 255, (2, 5, 3, size, size, 3), dtype=torch.uint8)
    for name in ("baseline", "stair", "bc"):
        torch.manual_seed(0)
        policy = load_preset(name).build(cfg)
        loss = policy.loss(batch)
        loss.backward()
        assert torch.isfinite(loss)
        assert policy.act(batch).shape == (2, cfg.horizon, 14)


def test_the_state_encoder_gives_the_head_a_relation_between_slots():
    """Alignment is relational: the chunk to learn is the gap between two slots' positions.
    A BC head on the state encoder's tokens must fit it (per-slot tokens alone left that to
    the layers after them, and at a small width they did not find it)."""
    from stair_bench.policy.encoder import StateEncoder

    torch.manual_seed(0)
    enc = StateEncoder(slots=3, n_tasks=1, dim=32)
    head = torch.nn.Linear(enc.n_tokens * 32, 3)
    state = torch.randn(512, 27)
    enc.fit(state)
    target = state[:, 9:12] - state[:, 18:21]  # slot 1's position relative to slot 2's
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=3e-3)
    batch = {"state": state, "task": torch.zeros(512, dtype=torch.long)}
    for _ in range(300):
        loss = (head(enc(batch, torch.zeros(512, 14)).flatten(1)) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * target.var().item()


def test_a_number_constant_in_the_data_is_not_blown_up_by_its_tiny_std():
    """An idle arm's TCP is constant in a task's demos; in closed loop it drifts by a
    millimetre. That must stay a small input, not tens of standard deviations."""
    from stair_bench.policy.encoder import StateEncoder
    from stair_bench.policy.models import QPOS_STD_FLOOR, Normalizer

    enc = StateEncoder(slots=1, n_tasks=1, dim=8)
    state = torch.randn(100, 9)
    state[:, 0] = 0.3  # constant in the data
    enc.fit(state)
    drifted = ((torch.tensor([0.301]) - enc.mean[0]) / enc.std[0]).abs().item()
    assert drifted <= 0.1 + 1e-6
    qnorm = Normalizer(14, QPOS_STD_FLOOR).fit(torch.zeros(100, 14))
    assert qnorm(torch.full((1, 14), 1e-3)).abs().max().item() <= 0.1 + 1e-6


def test_augmentation_shifts_and_jitters_reproducibly_and_only_in_training():
    from stair_bench.policy.augment import augment_images
    from stair_bench.policy.models import ChunkPolicy, ModelConfig

    images = torch.zeros(2, 3, 16, 16, 3, dtype=torch.uint8)
    images[..., 6:10, 6:10, :] = 200  # a bright square in the middle of every view
    a = augment_images(images, torch.Generator().manual_seed(3), pad=4, jitter=0.0)
    b = augment_images(images, torch.Generator().manual_seed(3), pad=4, jitter=0.0)
    assert a.shape == images.shape and a.dtype == torch.uint8 and torch.equal(a, b)
    ys, xs = [], []
    for img in a.reshape(6, 16, 16, 3):
        rows, cols = torch.nonzero(img[..., 0] == 200, as_tuple=True)
        assert len(rows) == 16  # the square survives whole, shifted by at most the pad
        ys.append(int(rows.min()))
        xs.append(int(cols.min()))
    assert all(2 <= v <= 10 for v in ys + xs) and len(set(zip(ys, xs, strict=True))) > 1
    jittered = augment_images(images, torch.Generator().manual_seed(4), pad=0, jitter=0.1)
    ratio = jittered.float().mean(dim=(1, 2, 3, 4)) / images.float().mean(dim=(1, 2, 3, 4))
    assert ((ratio > 0.85) & (ratio < 1.15)).all() and not torch.equal(jittered, images)

    cfg = ModelConfig(n_tasks=6, horizon=8, dim=32, cnn_width=8, queries=4, query_layers=1, expert_layers=1)
    policy = ChunkPolicy(cfg)
    policy.noise = torch.Generator().manual_seed(0)
    batch = {**_batch(), "images": images[:1].expand(3, -1, -1, -1, -1).contiguous()}
    assert not torch.equal(policy.augmented(batch)["images"], batch["images"])  # training mode
    policy.eval()
    assert policy.augmented(batch) is batch
    policy.train()
    off = ChunkPolicy(ModelConfig(**{**cfg.__dict__, "augment": False}))
    assert off.augmented(batch) is batch
