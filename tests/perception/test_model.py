"""MambaXCTrack: SSMX-Corr against a naive per-submap loop, ablation switches, shapes, decode/targets."""
import pytest
import torch
import torch.nn.functional as F

from needle.errors import ConfigError
from needle.perception.model import build_model, preset
from needle.perception.model.cis import unfold_submaps
from needle.perception.model.prediction_head import decode, head_targets
from needle.perception.model.ssmx_corr import ConvXCorr, SSMXCorr
from needle.perception.scan import selective_scan_ref

TINY = dict(search_size=64, template_size=32, dim=8, heads=2, state=4, motion_length=6, motion_token_stride=2,
            head_channels=8, lite_widths=(4, 8, 8))


def tiny(variant="baseline", **extra):
    return preset("lite", variant, **{**TINY, **extra})


def inputs(config, batch=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    template = torch.rand(batch, 1, config.template_size, config.template_size, generator=gen)
    search = torch.rand(batch, 1, config.search_size, config.search_size, generator=gen)
    motion = torch.randn(batch, config.motion_length, 2, generator=gen) * 3
    return template, search, motion


def run(model, *args):
    with torch.no_grad():
        return model.eval()(*args)


def naive_ssmx_corr(corr: SSMXCorr, x, z, m):
    """Build each submap's four sequences with flips/transposes, scan each one, undo, average, fold."""
    batch, channels, hx, _ = x.shape
    hz = corr.hz
    stride = hz // 2
    out = torch.zeros_like(x)
    count = torch.zeros(1, 1, hx, hx)
    A = -torch.exp(corr.A_log)
    zmap = z.view(batch, channels, hz, hz)
    side = (hx - hz) // stride + 1
    for r in range(side):
        for c in range(side):
            xi = x[:, :, r * stride:r * stride + hz, c * stride:c * stride + hz]
            acc = 0
            for k in range(4):
                def scan_dir(t):
                    t = t.transpose(2, 3) if k in (1, 3) else t
                    t = t.flatten(2)
                    return t.flip(2) if k in (2, 3) else t
                pair = torch.stack([scan_dir(zmap), scan_dir(xi)], dim=3).flatten(2)      # z, x alternate
                seq = torch.cat([m, pair], dim=2)                                         # m first
                proj = torch.einsum("bdl,cd->bcl", seq, corr.x_proj[k])
                dt_low, Bk, Ck = proj.split([corr.R, corr.N, corr.N], dim=1)
                delta = F.softplus(torch.einsum("brl,dr->bdl", dt_low, corr.dt_proj[k]) + corr.dt_bias[k].view(1, -1, 1))
                sl = slice(k * channels, (k + 1) * channels)
                y = selective_scan_ref(seq, delta, A[sl], Bk.unsqueeze(1), Ck.unsqueeze(1), corr.skip[sl])
                y_x = y[:, :, m.shape[2] + 1::2]                                          # drop m-hat, z-hat
                y_x = y_x.flip(2) if k in (2, 3) else y_x
                y_x = y_x.view(batch, channels, hz, hz)
                acc = acc + (y_x.transpose(2, 3) if k in (1, 3) else y_x)
            out[:, :, r * stride:r * stride + hz, c * stride:c * stride + hz] += acc / 4
            count[:, :, r * stride:r * stride + hz, c * stride:c * stride + hz] += 1
    return out / count


def test_ssmx_corr_equals_naive_per_submap_construction():
    config = tiny(scan_backend="reference")
    corr = SSMXCorr(config)
    gen = torch.Generator().manual_seed(4)
    D = config.inner
    x = torch.randn(2, D, config.search_feat, config.search_feat, generator=gen)
    z = torch.randn(2, D, config.template_feat ** 2, generator=gen)
    m = torch.randn(2, D, config.motion_tokens, generator=gen)
    with torch.no_grad():
        fast = corr(x, z, m)
        naive = naive_ssmx_corr(corr, x, z, m)
    torch.testing.assert_close(fast, naive, rtol=1e-4, atol=1e-5)


def test_ssmx_corr_cpu_kernel_and_reference_backends_agree():
    model_ref = build_model(tiny(scan_backend="reference"))
    model_cpu = build_model(tiny(scan_backend="cpu"))
    model_cpu.load_state_dict(model_ref.state_dict())
    args = inputs(model_ref.config)
    for key, value in run(model_ref, *args).items():
        torch.testing.assert_close(run(model_cpu, *args)[key], value, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["lite", "paper"])
def test_shapes_for_both_presets(name):
    config = preset(name)
    model = build_model(config)
    template, search, motion = inputs(config, batch=1)
    maps = run(model, template, search, motion)
    side = config.search_feat
    assert maps["score"].shape == (1, 1, side, side)
    assert maps["size"].shape == (1, 2, side, side) and maps["offset"].shape == (1, 2, side, side)
    assert torch.isfinite(maps["score"]).all()
    boxes, confidence = model.decode(maps)
    assert boxes.shape == (1, 4) and 0.0 <= confidence.item() <= 1.0
    if name == "paper":   # the paper's sizes: 24 x 24 search, 12 x 12 template, 9 submaps, 60 + 2 x 144 tokens
        assert (config.search_feat, config.template_feat, config.submaps_per_side ** 2) == (24, 12, 9)
        assert config.sequence_length == 60 + 2 * 144 and config.inner == 256 and config.heads == 4


def test_motion_changes_output_and_no_motion_variant_ignores_it():
    args = inputs(tiny())
    other_motion = args[2] + 5.0
    base = build_model(tiny())
    assert not torch.allclose(run(base, *args)["score"], run(base, args[0], args[1], other_motion)["score"])
    no_motion = build_model(tiny("v4"))
    assert no_motion.motion_embed is None and no_motion.config.motion_tokens == 0
    ref = run(no_motion, *args)
    for key in ref:
        assert torch.equal(run(no_motion, args[0], args[1], other_motion)[key], ref[key])
        assert torch.equal(run(no_motion, args[0], args[1], None)[key], ref[key])
    with pytest.raises(ValueError, match="motion"):
        run(base, args[0], args[1], None)


def test_template_and_motion_reach_every_submap_of_ssmx_corr():
    config = tiny()
    corr = SSMXCorr(config)
    D = config.inner
    x = torch.randn(1, D, config.search_feat, config.search_feat)
    z = torch.randn(1, D, config.template_feat ** 2)
    m = torch.randn(1, D, config.motion_tokens)
    with torch.no_grad():
        base = corr(x, z, m)
        for changed in (corr(x, z + 1.0, m), corr(x, z, m + 1.0)):
            per_submap = (unfold_submaps(changed - base, config.template_feat).abs().amax(dim=(2, 3)))
            assert (per_submap > 1e-4).all()        # every submap's output depends on z and on m
    model = build_model(config)
    template, search, motion = inputs(config)
    diff = run(model, template, search, motion)["score"] - run(model, torch.rand_like(template), search, motion)["score"]
    assert diff.abs().max() > 1e-7                  # small at random init, exactly 0 if z were ignored


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_scan_order_variants_change_the_computation(variant):
    base = build_model(tiny())
    changed = build_model(tiny(variant))
    assert changed.heads[0].corr.orders.tolist() != base.heads[0].corr.orders.tolist()
    if variant == "v1":   # same parameter shapes: the same weights give different outputs
        changed.load_state_dict(base.state_dict())
    else:                 # v2: one direction, one set of SSM parameters
        assert changed.heads[0].corr.K == 1 and changed.heads[0].corr.A_log.shape[0] == tiny().inner
    args = inputs(tiny())
    assert not torch.allclose(run(base, *args)["score"], run(changed, *args)["score"])


def test_convx_corr_variant_is_depthwise_cross_correlation():
    config = tiny("v3")
    model = build_model(config)
    assert isinstance(model.heads[0].corr, ConvXCorr)
    corr = ConvXCorr(config)
    D, hz, hx = config.inner, config.template_feat, config.search_feat
    x = torch.randn(1, D, hx, hx)
    z = torch.randn(1, D, hz * hz)
    with torch.no_grad():
        out = corr(x, z, None)
    zmap = z.view(1, D, hz, hz)
    padded = F.pad(x, (hz // 2, hz - 1 - hz // 2) * 2)
    i, j = 3, 5
    expected = (padded[0, :, i:i + hz, j:j + hz] * zmap[0]).sum((1, 2)) / hz ** 2
    torch.testing.assert_close(out[0, :, i, j], expected, rtol=1e-4, atol=1e-5)
    # motion still reaches the v3 model (as a bias), and the forward runs end to end
    args = inputs(config)
    assert not torch.allclose(run(model, *args)["score"], run(model, args[0], args[1], args[2] + 5)["score"])


def test_motion_variants_raw_and_queue_lengths():
    assert preset("lite", "v5").motion == "absolute"
    assert build_model(tiny("v5")).motion_embed.scale == tiny("v5").absolute_scale_px
    assert preset("paper", "v6").motion_length == 120 and preset("paper", "v6").sequence_length == 120 + 288
    assert preset("paper", "v7").motion_length == 30 and preset("paper", "v7").sequence_length == 30 + 288
    for variant, length in (("v6", 12), ("v7", 4)):
        config = tiny(variant, motion_length=length)
        model = build_model(config)
        template, search, _ = inputs(config)
        maps = run(model, template, search, torch.randn(2, length, 2))
        assert maps["score"].shape[-1] == config.search_feat
        assert model.heads[0].corr.orders.shape[1] == length // 2 + 2 * config.template_feat ** 2


def test_every_variant_of_the_lite_preset_builds_and_a_short_history_is_padded_at_the_oldest_end():
    from needle.perception.model.config import VARIANTS
    from needle.perception.model.motion import MotionEmbedding

    for variant in VARIANTS:
        build_model(preset("lite", variant))
        preset("paper", variant)
    config = preset("lite", "v7")            # T = 30, 4 displacements per token: 8 tokens, the oldest padded
    assert config.motion_tokens == 8
    embed = MotionEmbedding(config).eval()
    motion = torch.randn(1, 30, 2)
    padded = torch.cat([torch.zeros(1, 2, 2), motion], dim=1).reshape(1, 8, 8) / embed.scale
    with torch.no_grad():
        assert torch.allclose(embed(motion), embed.embed(padded) + embed.position)


def test_bad_configs_are_config_errors():
    with pytest.raises(ConfigError, match="template feature size"):
        preset("lite", search_size=64, template_size=24)
    with pytest.raises(ConfigError, match="unknown"):
        preset("huge")
    with pytest.raises(ConfigError, match="unknown"):
        preset("lite", "v9")


def test_decode_inverts_head_targets():
    search_size, side = 128, 16
    boxes = torch.tensor([[40.3, 50.7, 12.0, 18.0], [100.0, 3.0, 20.0, 8.0]])
    target = head_targets(boxes, search_size, side)
    maps = {"score": torch.full((2, 1, side, side), -5.0), "size": torch.zeros(2, 2, side, side),
            "offset": torch.zeros(2, 2, side, side)}
    for b in range(2):
        row, col = divmod(int(target["index"][b]), side)
        maps["score"][b, 0, row, col] = 3.0
        maps["size"][b, :, row, col] = target["size"][b]
        maps["offset"][b, :, row, col] = target["offset"][b]
        assert target["score"][b, 0, row, col] == 1.0
    decoded, confidence = decode(maps, search_size)
    torch.testing.assert_close(decoded, boxes, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(confidence, torch.sigmoid(torch.tensor([3.0, 3.0])))
    invisible = head_targets(boxes, search_size, side, visible=torch.tensor([True, False]))
    assert invisible["score"][1].max() == 0.0 and invisible["score"][0].max() == 1.0


def test_training_step_backpropagates_through_the_fast_scan():
    model = build_model(tiny(scan_backend="cpu")).train()
    template, search, motion = inputs(tiny())
    maps = model(template, search, motion)
    loss = maps["score"].mean() + maps["size"].mean()
    loss.backward()
    corr = model.heads[0].corr
    for param in (corr.A_log, corr.x_proj, corr.dt_bias, model.backbone.project.weight, model.motion_embed.embed.weight):
        assert param.grad is not None and torch.isfinite(param.grad).all() and param.grad.abs().sum() > 0


def test_tracking_loss_is_small_for_the_target_and_trains_the_head():
    from needle.perception.model.loss import giou, tracking_loss
    search_size, side = 64, 8
    boxes = torch.tensor([[20.0, 24.0, 10.0, 8.0], [5.0, 40.0, 6.0, 6.0]])
    visible = torch.tensor([True, False])
    target = head_targets(boxes, search_size, side, visible=visible)
    perfect = {"score": torch.logit(target["score"].clamp(1e-4, 1 - 1e-4)),
               "size": torch.zeros(2, 2, side, side), "offset": torch.zeros(2, 2, side, side)}
    for b in range(2):
        row, col = divmod(int(target["index"][b]), side)
        perfect["size"][b, :, row, col] = target["size"][b]
        perfect["offset"][b, :, row, col] = target["offset"][b]
    good = tracking_loss(perfect, target, search_size, visible)
    bad = tracking_loss({k: v.flip(-1).flip(-2) for k, v in perfect.items()}, target, search_size, visible)
    assert good["l1"] < 1e-5 and good["giou"] < 1e-5 and good["total"] < bad["total"]
    assert giou(boxes, boxes).allclose(torch.ones(2))
    model = build_model(tiny(scan_backend="cpu")).train()
    template, search, motion = inputs(tiny())
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    batch_boxes = torch.tensor([[26.0, 26.0, 12.0, 12.0]] * 2)
    losses = []
    for _ in range(8):
        maps = model(template, search, motion)
        loss = tracking_loss(maps, head_targets(batch_boxes, 64, 8), 64)["total"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


def test_motion_of_the_wrong_length_is_refused_clearly():
    model = build_model(tiny())
    template, search, _ = inputs(tiny())
    with pytest.raises(ValueError, match=r"\(B, 6, 2\)"):
        run(model, template, search, torch.zeros(2, 5, 2))
