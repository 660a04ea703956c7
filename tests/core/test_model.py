"""The model API: step() == forward(), encoders, persistence, bad model directories."""

from __future__ import annotations

import json

import pytest
import torch

from pipeline.core.errors import LatmosModelError
from pipeline.core.model import BackboneState, TaskModel, TaskModelConfig


@pytest.mark.parametrize("backbone", ["attention", "gru", "ssm"])
@pytest.mark.parametrize("encoder", [None, {"type": "mlp", "out_dim": 8, "hidden": 16}])
def test_step_equals_forward(backbone, encoder):
    torch.manual_seed(0)
    m = TaskModel(TaskModelConfig(obs_shape=[6], hidden_dim=32, backbone=backbone, num_layers=2, num_heads=4,
                                  encoder=encoder)).eval().double()
    x = torch.randn(3, 9, 6, dtype=torch.float64)  # float64: the two orders of summation agree to rounding
    with torch.no_grad():
        full = m(x)
        state = m.init_state(3)
        lat, log = [], []
        for t in range(9):
            o, state = m.step(x[:, t], state)
            lat.append(o.latent)
            log.append(o.accept_logits)
    assert state.length == 9
    assert torch.allclose(torch.stack(lat, 1), full.latent, rtol=1e-10, atol=1e-12)
    assert torch.allclose(torch.stack(log, 1), full.accept_logits, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("backbone", ["attention", "gru", "ssm"])
def test_causal_and_padding_invariant(backbone):
    """Outputs at step t never depend on later steps (so right padding is harmless)."""
    torch.manual_seed(1)
    m = TaskModel(TaskModelConfig(obs_shape=[4], hidden_dim=16, backbone=backbone, num_layers=2, num_heads=2)).eval()
    x = torch.randn(1, 6, 4)
    y = x.clone()
    y[:, 4:] = torch.randn(1, 2, 4) * 10
    with torch.no_grad():
        a, b = m(x).latent, m(y).latent
    assert torch.allclose(a[:, :4], b[:, :4], atol=1e-5)
    assert not torch.allclose(a[:, 4:], b[:, 4:], atol=1e-3)


def test_state_gather_for_search():
    """A parent's cached state expanded to several children equals stepping each child alone."""
    torch.manual_seed(2)
    m = TaskModel(TaskModelConfig(obs_shape=[5], hidden_dim=16, num_layers=2, num_heads=2)).eval()
    prefix = torch.randn(1, 4, 5)
    children = torch.randn(3, 5)
    with torch.no_grad():
        st = m.init_state(1)
        for t in range(4):
            _, st = m.step(prefix[:, t], st)
        out, _ = m.step(children, st.index_select([0, 0, 0]))
        full = m(torch.cat([prefix.expand(3, -1, -1), children[:, None]], 1)).latent[:, -1]
    assert torch.allclose(out.latent, full, atol=1e-5)
    both = BackboneState.cat([st, st])
    assert both.batch_size == 2


def _double_model(**kw) -> TaskModel:
    torch.manual_seed(11)
    cfg = dict(obs_shape=[6], hidden_dim=32, num_layers=2, num_heads=4, max_len=128)
    return TaskModel(TaskModelConfig(**{**cfg, **kw})).eval().double()


def test_attention_step_past_growth_boundaries():
    """Many steps through several capacity doublings (1 -> 2 -> ... -> 64) still equal forward()."""
    m = _double_model()
    x = torch.randn(2, 40, 6, dtype=torch.float64)
    with torch.no_grad():
        full = m(x).latent
        state = m.backbone.init_state(2, capacity=1)
        caps, lat = [], []
        for t in range(40):
            o, state = m.step(x[:, t], state)
            lat.append(o.latent)
            caps.append(state.tensors["kv"].shape[4])
    assert sorted(set(caps)) == [1, 2, 4, 8, 16, 32, 64]
    assert torch.allclose(torch.stack(lat, 1), full, rtol=1e-10, atol=1e-12)


def test_attention_step_in_place_keeps_branches():
    """step() writes in place, yet stepping one state twice (two branches) leaves the first intact."""
    m = _double_model()
    x = torch.randn(1, 5, 6, dtype=torch.float64)
    a, b = torch.randn(1, 6, dtype=torch.float64), torch.randn(1, 6, dtype=torch.float64)
    with torch.no_grad():
        st = m.init_state(1)
        for t in range(5):
            _, st = m.step(x[:, t], st)
        _, sa = m.step(a, st)
        buf = sa.tensors["kv"]
        _, sb = m.step(b, st)  # the buffer is already written past st.length: this one copies
        assert sa.tensors["kv"] is buf and sb.tensors["kv"] is not buf
        after = torch.randn(1, 6, dtype=torch.float64)
        oa, _ = m.step(after, sa)
        ob, _ = m.step(after, sb)
        fa = m(torch.cat([x, a[:, None], after[:, None]], 1)).latent[:, -1]
        fb = m(torch.cat([x, b[:, None], after[:, None]], 1)).latent[:, -1]
    assert torch.allclose(oa.latent, fa, rtol=1e-10, atol=1e-12)
    assert torch.allclose(ob.latent, fb, rtol=1e-10, atol=1e-12)


def test_state_gather_and_concat_for_planner():
    """The planner's use: a batch of parents, children gathered by parent index (batched, with
    repeats), states of different depths' buffers concatenated; each child equals forward() on its path."""
    m = _double_model()
    paths = torch.randn(3, 7, 6, dtype=torch.float64)
    with torch.no_grad():
        st = m.init_state(3)
        for t in range(7):
            _, st = m.step(paths[:, t], st)
        other = m.backbone.init_state(2, capacity=1)  # same length, smaller buffer (capacity 8 vs 16)
        for t in range(7):
            _, other = m.step(paths[:2, t], other)
        assert other.tensors["kv"].shape[4] != st.tensors["kv"].shape[4]
        both = BackboneState.cat([st, other])  # rows 0..2 = st, 3..4 = other (paths 0, 1)
        assert both.batch_size == 5 and both.length == 7
        parent = torch.tensor([2, 0, 0, 4, 1, 3])
        kids = torch.randn(6, 6, dtype=torch.float64)
        out, new = m.step(kids, both.index_select(parent))
        src = torch.tensor([0, 1, 2, 0, 1])[parent]
        full = m(torch.cat([paths[src], kids[:, None]], 1)).latent[:, -1]
    assert new.length == 8 and new.batch_size == 6
    assert torch.allclose(out.latent, full, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="different lengths"):
        BackboneState.cat([st, m.init_state(1)])


def test_attention_step_with_autograd_matches_forward_gradients():
    """With gradients on, step() copies before writing, so backward through several steps works and
    gives forward()'s gradients."""
    m = _double_model(dropout=0.0)
    x = torch.randn(2, 6, 6, dtype=torch.float64)
    m.zero_grad()
    m(x).latent[:, -1].sum().backward()
    g_full = [p.grad.clone() for p in m.parameters() if p.grad is not None]
    m.zero_grad()
    st = m.init_state(2)
    for t in range(6):
        o, st = m.step(x[:, t], st)
    o.latent.sum().backward()
    g_step = [p.grad.clone() for p in m.parameters() if p.grad is not None]
    assert len(g_full) == len(g_step)
    for a, b in zip(g_full, g_step, strict=True):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10)


def test_image_encoder_and_roundtrip(tmp_path):
    torch.manual_seed(3)
    cfg = TaskModelConfig(obs_shape=[3, 16, 16], hidden_dim=16, num_layers=1, num_heads=2,
                          encoder={"type": "cnn", "out_dim": 8, "channels": [4, 8]}, encoder_concat=False,
                          meta={"obs": "image"})
    m = TaskModel(cfg).eval()
    x = torch.randint(0, 256, (2, 3, 3, 16, 16), dtype=torch.uint8)
    m.save_pretrained(tmp_path / "m")
    assert {p.name for p in (tmp_path / "m").iterdir()} == {"config.json", "model.safetensors", "README.md"}
    m2 = TaskModel.from_pretrained(tmp_path / "m")
    assert m2.config.meta == {"obs": "image"}
    with torch.no_grad():
        assert torch.equal(m(x).accept_logits, m2(x).accept_logits)


def test_bad_model_dirs(tmp_path):
    with pytest.raises(LatmosModelError, match="not a TaskModel directory"):
        TaskModel.from_pretrained(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert"}))
    (tmp_path / "model.safetensors").write_bytes(b"junk")
    with pytest.raises(LatmosModelError, match="not a LATMOS TaskModel config"):
        TaskModel.from_pretrained(tmp_path)
    TaskModel(TaskModelConfig(obs_shape=[4], hidden_dim=8, num_layers=1, num_heads=2)).save_pretrained(tmp_path / "a")
    (tmp_path / "a" / "model.safetensors").write_bytes(b"\x00" * 10)
    with pytest.raises(LatmosModelError, match="unreadable weights"):
        TaskModel.from_pretrained(tmp_path / "a")


def test_obs_shape_mismatch():
    m = TaskModel(TaskModelConfig(obs_shape=[4], hidden_dim=8, num_layers=1, num_heads=2))
    with pytest.raises(LatmosModelError, match="does not match"):
        m(torch.randn(1, 3, 5))


def test_cnn_flatten_pool_sees_position():
    """pool=flatten keeps the layout: the same blob at two places gives different codes."""
    torch.manual_seed(4)
    cfg = TaskModelConfig(obs_shape=[1, 8, 8], hidden_dim=8, num_layers=1, num_heads=2, encoder_concat=False,
                          encoder={"type": "cnn", "out_dim": 8, "channels": [4], "pool": "flatten"})
    m = TaskModel(cfg).eval()
    a, b = torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8)
    a[0, 0, 1, 1] = b[0, 0, 5, 5] = 1.0
    with torch.no_grad():
        assert not torch.allclose(m.encoder(a), m.encoder(b), atol=1e-4)


@pytest.mark.parametrize("backbone,batch_norm", [("gru", False), ("gru", True), ("attention", True)])
def test_patch_encoder_step_equals_forward(backbone, batch_norm):
    """The tile (patch) embedding encoder: step() == forward(), one feature vector per tile."""
    torch.manual_seed(5)
    cfg = TaskModelConfig(obs_shape=[3, 12, 8], hidden_dim=16, backbone=backbone, num_layers=1, num_heads=2,
                          encoder_concat=False,
                          encoder={"type": "cnn", "out_dim": 8, "patch": 4, "channels": [6, 5], "pool": "flatten",
                                   "batch_norm": batch_norm})
    m = TaskModel(cfg)
    assert m.encoder.fc.in_features == 5 * 3 * 2  # 5 channels on the 3x2 grid of 4x4 tiles
    x = torch.randint(0, 256, (2, 5, 3, 12, 8), dtype=torch.uint8)
    if batch_norm:  # a few training-mode passes move the running statistics away from (0, 1)
        with torch.no_grad():
            for _ in range(3):
                m(x)
        assert float(m.encoder.norm.running_mean.abs().max()) > 0.01
    m.eval()
    with torch.no_grad():
        full = m(x)
        state = m.init_state(2)
        logits = []
        for t in range(5):
            o, state = m.step(x[:, t], state)
            logits.append(o.accept_logits)
        assert torch.allclose(torch.stack(logits, 1), full.accept_logits, atol=1e-5)
        # a tile's code depends on that tile only: changing one pixel of tile (0, 0) changes only its features
        a = x[0, 0].clone()[None]
        b = a.clone()
        b[0, :, 1, 2] = 255 - b[0, :, 1, 2]
        ya, yb = m.encoder.conv(a.float() / 255), m.encoder.conv(b.float() / 255)
        assert not torch.allclose(ya[..., 0, 0], yb[..., 0, 0])
        assert torch.equal(ya[..., 1:, :], yb[..., 1:, :]) and torch.equal(ya[..., 0, 1:], yb[..., 0, 1:])


@pytest.mark.parametrize("pool,dtype", [("flatten", torch.uint8), ("mean", torch.float32)])
def test_patch_encoder_small_batch_path_equals_convs(pool, dtype):
    """Small batches (a search step's children) run the tile embedding as matmuls: same function."""
    torch.manual_seed(7)
    from pipeline.core.encoders import CNNEncoder

    enc = CNNEncoder([3, 12, 8], 6, [5, 4], pool, patch=4, batch_norm=True)
    x = torch.randint(0, 256, (enc.SMALL_BATCH + 4, 3, 12, 8), dtype=torch.uint8)
    x = x if dtype == torch.uint8 else x.float() / 255
    enc.train()
    with torch.no_grad():
        enc(x)  # move the running statistics
    enc.eval()
    with torch.no_grad():
        big = enc(x)  # > SMALL_BATCH frames: the convs
        small = enc(x[:3])  # the matmul path
    assert small.shape == (3, 6)
    assert torch.allclose(small, big[:3], atol=1e-5)


@pytest.mark.parametrize("patch", [1, 2, 4])
def test_tile_vocabulary_rebuilds_the_frames(patch, monkeypatch):
    import numpy as np

    from pipeline.core.encoders import tile_vocabulary

    rng = np.random.default_rng(patch)
    palette = rng.integers(0, 256, (5, 3, patch, patch), dtype=np.uint8)
    cells = rng.integers(0, 5, (7, 3, 2))  # 7 frames of 3x2 cells
    frames = palette[cells].transpose(0, 3, 1, 4, 2, 5).reshape(7, 3, 3 * patch, 2 * patch)
    frames = np.ascontiguousarray(frames)
    torch.manual_seed(0)
    m = TaskModel(TaskModelConfig(obs_shape=[3, 3 * patch, 2 * patch], hidden_dim=8, backbone="gru", num_layers=1,
                                  encoder_concat=False, encoder={"type": "cnn", "out_dim": 4, "patch": patch,
                                                                 "channels": [5, 3], "pool": "flatten",
                                                                 "batch_norm": True})).eval()
    for collide in (False, True):
        if collide:  # every tile hashed alike: the check catches it and the exact sort takes over
            import pandas as pd
            monkeypatch.setattr(pd, "factorize", lambda key: (np.zeros(len(key), np.int64), key[:1]))
        vocab, ids = tile_vocabulary(frames, patch)
        assert len(vocab) == len(np.unique(cells)) and ids.shape == (7, 6)
        split = m.encoder.split_tiles(torch.from_numpy(frames))
        assert torch.equal(torch.from_numpy(vocab)[torch.from_numpy(ids)], split)
        with torch.no_grad():
            assert torch.allclose(m.embed_tile_ids(torch.from_numpy(vocab), torch.from_numpy(ids)),
                                  m.embed_obs(torch.from_numpy(frames)), atol=1e-5)
    with pytest.raises(LatmosModelError, match="does not divide the frame size"):
        tile_vocabulary(frames, patch + 1)


def test_keypoint_encoder_paths_agree():
    """keypoints: per-channel soft-argmax cell coordinates; convs, small-batch matmuls and tile ids agree."""
    import numpy as np

    from pipeline.core.encoders import tile_vocabulary

    rng = np.random.default_rng(3)
    palette = rng.integers(0, 256, (5, 3, 2, 2), dtype=np.uint8)
    cells = rng.integers(0, 5, (20, 4, 3))
    cells[:2] %= 4  # tile 4 is absent from frames 0 and 1 (used below)
    frames = np.ascontiguousarray(palette[cells].transpose(0, 3, 1, 4, 2, 5).reshape(20, 3, 8, 6))
    torch.manual_seed(0)
    m = TaskModel(TaskModelConfig(obs_shape=[3, 8, 6], hidden_dim=8, backbone="gru", num_layers=1, encoder_concat=False,
                                  encoder={"type": "cnn", "out_dim": 4, "patch": 2, "channels": [5, 3], "pool": "flatten",
                                           "batch_norm": True, "keypoints": True}))
    assert m.encoder.fc.in_features == 3 * 12 + 2 * 3
    vocab, ids = tile_vocabulary(frames, 2)
    v, i, x = torch.from_numpy(vocab), torch.from_numpy(ids), torch.from_numpy(frames)
    for train in (True, False):
        m.train(train)
        with torch.no_grad():
            assert torch.allclose(m.embed_tile_ids(v, i), m.embed_obs(x), atol=1e-5)  # 20 frames: the convs
            if not train:
                assert torch.allclose(m.embed_obs(x[:3]), m.embed_obs(x)[:3], atol=1e-5)  # matmul path
    # a tile absent from a frame with a code far above the present ones must not underflow the
    # count-based softmax (the shift is per frame, as in softmax): white tile 4, dark others, big weights
    m.eval()
    pal = np.zeros_like(palette)
    pal[4] = 255
    f2 = np.ascontiguousarray(pal[cells].transpose(0, 3, 1, 4, 2, 5).reshape(20, 3, 8, 6))
    v2, i2 = (torch.from_numpy(t) for t in tile_vocabulary(f2, 2))
    with torch.no_grad():
        for conv in m.encoder.conv:
            if isinstance(conv, torch.nn.Conv2d):
                conv.weight.fill_(10.0)
                conv.bias.zero_()
        codes = m.encoder.tile_codes(v2)
        assert float(codes.max() - codes.min()) > 1000  # exp(-1000) is 0 in float32
        a, b = m.embed_tile_ids(v2, i2[:2]), m.embed_obs(torch.from_numpy(f2[:2]))
    assert torch.isfinite(a).all() and torch.allclose(a, b, atol=1e-4)
    with pytest.raises(LatmosModelError, match="keypoints must be true or false"):
        TaskModel(TaskModelConfig(obs_shape=[3, 8, 6], hidden_dim=8, num_layers=1, num_heads=2, encoder_concat=False,
                                  encoder={"type": "cnn", "patch": 2, "pool": "flatten", "keypoints": 1}))


def test_gru_step_is_bit_identical_to_nn_gru():
    """The fused per-layer cell step gives exactly nn.GRU's one-step result."""
    torch.manual_seed(8)
    m = TaskModel(TaskModelConfig(obs_shape=[5], hidden_dim=16, backbone="gru", num_layers=3)).eval()
    st = m.init_state(4)
    x = torch.randn(4, 5)
    with torch.no_grad():
        _, st = m.step(x, st)
        out, st2 = m.step(x * 2, st)
        g = m.backbone.gru
        y, h = g(m.embed_obs(x * 2)[:, None], st.tensors["h"].transpose(0, 1).contiguous())
    assert torch.equal(out.latent, y[:, 0])
    assert torch.equal(st2.tensors["h"], h.transpose(0, 1))


def test_batch_norm_encoder_training_forward_ignores_padding():
    """In training mode the BatchNorm statistics come from the real frames only."""
    torch.manual_seed(6)
    cfg = TaskModelConfig(obs_shape=[3, 8, 8], hidden_dim=8, backbone="gru", num_layers=1, encoder_concat=False, dropout=0.0,
                          encoder={"type": "cnn", "out_dim": 4, "patch": 4, "channels": [4], "pool": "flatten",
                                   "batch_norm": True})
    m = TaskModel(cfg).train()
    x = torch.randint(0, 256, (3, 4, 3, 8, 8), dtype=torch.uint8)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    y = x.clone()
    y[~mask] = 255 - y[~mask]  # different padding content
    with torch.no_grad():
        a, b = m(x, mask).accept_logits, m(y, mask).accept_logits
    assert torch.allclose(a[mask], b[mask], atol=1e-6)


@pytest.mark.parametrize("extra,match", [({"patch": 3}, "does not divide the image size 12x8"),
                                         ({"patch": 0}, "positive int"), ({"patch": "4"}, "positive int"),
                                         ({"patch": True}, "positive int"), ({"patch": 4, "batch_norm": "yes"}, "true or false")])
def test_patch_encoder_bad_spec(extra, match):
    with pytest.raises(LatmosModelError, match=match):
        TaskModel(TaskModelConfig(obs_shape=[3, 12, 8], hidden_dim=8, num_layers=1, num_heads=2, encoder_concat=False,
                                  encoder={"type": "cnn", "pool": "flatten", **extra}))


def test_next_observation_head(tmp_path):
    vocab = [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]
    cfg = TaskModelConfig(obs_shape=[2], hidden_dim=8, backbone="gru", num_layers=1, dropout=0.0, next_vocab=vocab)
    torch.manual_seed(0)
    m = TaskModel(cfg).eval()
    v = torch.tensor(vocab)
    ids = torch.tensor([[3, 0, 1, 2], [1, 1, 0, 0]])
    obs = v[ids] + 0.1 * torch.randn(2, 4, 2)  # noisy observations are read as their nearest entry
    mask = torch.tensor([[True] * 4, [True, True, False, False]])
    assert m.vocab_index(obs).tolist() == ids.tolist()
    with torch.no_grad():
        logits = m.next_logits(m(obs, mask).latent)
        p = m.obs_likelihood(obs, mask)
    assert logits.shape == (2, 5, 4)  # start distribution + one after every observation
    want = torch.softmax(logits[:, :-1], -1).gather(-1, ids[..., None])[..., 0] * mask
    assert torch.allclose(p, want) and (p[~mask] == 0).all() and ((p > 0) == mask).all()
    # the first step is scored by the start distribution, the same for every sequence
    assert torch.allclose(p[0, 0], torch.softmax(m.next_start, -1)[3])
    # training the head lowers its loss; a saved model gives the same likelihoods
    opt = torch.optim.Adam(m.parameters(), lr=0.05)
    with torch.no_grad():
        first = float(m.next_loss(obs, mask))
    m.train()
    for _ in range(30):
        opt.zero_grad()
        m.next_loss(obs, mask).backward()
        opt.step()
    m.eval()
    with torch.no_grad():
        assert float(m.next_loss(obs, mask)) < first
    m.save_pretrained(tmp_path / "n")
    back = TaskModel.from_pretrained(tmp_path / "n")
    with torch.no_grad():
        assert torch.equal(back.obs_likelihood(obs, mask), m.obs_likelihood(obs, mask))
    plain = TaskModel(TaskModelConfig(obs_shape=[2], hidden_dim=8, num_layers=1, num_heads=2))
    with pytest.raises(LatmosModelError, match="no next-observation head"):
        plain.obs_likelihood(obs, mask)
    with pytest.raises(LatmosModelError, match=r"next_vocab must hold >= 2 observations of shape \[2\]"):
        TaskModel(TaskModelConfig(obs_shape=[2], hidden_dim=8, num_layers=1, num_heads=2, next_vocab=[[0.0, 1.0, 1.0]]))


def test_step_head_roundtrip_and_absence(tmp_path):
    torch.manual_seed(0)
    m = TaskModel(TaskModelConfig(obs_shape=[5], hidden_dim=8, num_layers=1, num_heads=2, step_classes=7)).eval()
    x = torch.randn(2, 4, 5, dtype=torch.float64)
    m = m.double()
    with torch.no_grad():
        logits = m.step_logits(m(x).latent)
    assert logits.shape == (2, 4, 7)
    m.save_pretrained(tmp_path / "m")
    m2 = TaskModel.from_pretrained(tmp_path / "m").double()
    with torch.no_grad():
        assert torch.equal(m2.step_logits(m2(x).latent), logits)
    with pytest.raises(LatmosModelError, match="no step head"):
        TaskModel(TaskModelConfig(obs_shape=[5], hidden_dim=8, num_layers=1, num_heads=2)).step_logits(torch.zeros(8))
