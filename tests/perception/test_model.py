"""MambaXCTrack: SSMX-Corr (global and per-submap layouts) against naive loops, how far a change reaches
through the scan, the shipped per-submap checkpoints reproduced, ablation switches, shapes, decode/targets."""
from pathlib import Path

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


def scan_dir(t, k):
    """Direction k's order of a (B, D, H, W) map as a (B, D, H W) sequence (row/column-major, reversed)."""
    t = t.transpose(2, 3) if k in (1, 3) else t
    t = t.flatten(2)
    return t.flip(2) if k in (2, 3) else t


def unscan_dir(seq, k, side):
    seq = seq.flip(2) if k in (2, 3) else seq
    grid = seq.view(*seq.shape[:2], side, side)
    return grid.transpose(2, 3) if k in (1, 3) else grid


def scan_sequence(corr: SSMXCorr, seq, k):
    """Direction k's selective SSM over one (B, D, L) sequence, projections computed on that sequence."""
    channels = seq.shape[1]
    A = -torch.exp(corr.A_log)
    proj = torch.einsum("bdl,cd->bcl", seq, corr.x_proj[k])
    dt_low, Bk, Ck = proj.split([corr.R, corr.N, corr.N], dim=1)
    delta = F.softplus(torch.einsum("brl,dr->bdl", dt_low, corr.dt_proj[k]) + corr.dt_bias[k].view(1, -1, 1))
    sl = slice(k * channels, (k + 1) * channels)
    return selective_scan_ref(seq, delta, A[sl], Bk.unsqueeze(1), Ck.unsqueeze(1), corr.skip[sl])


def naive_ssmx_corr(corr: SSMXCorr, x, z, m, layout="per_submap"):
    """Build every direction's sequences with flips/transposes: per submap, or (global) the submaps' CIS
    sequences back to back, visited in the direction's own order over the submap grid. Scan, undo,
    drop m-hat and z-hat, average the directions, fold."""
    batch, channels, hx, _ = x.shape
    hz = corr.hz
    stride = hz // 2
    side = (hx - hz) // stride + 1
    zmap = z.view(batch, channels, hz, hz)
    cells = [(r * stride, c * stride) for r in range(side) for c in range(side)]       # row-major submaps
    x_hat = torch.zeros(len(cells), batch, channels, hz, hz)

    def cis(i, k):
        r, c = cells[i]
        pair = torch.stack([scan_dir(zmap, k), scan_dir(x[:, :, r:r + hz, c:c + hz], k)], dim=3).flatten(2)
        return torch.cat([m, pair], dim=2)                                            # m first, z / x_i alternate

    chunk = m.shape[2] + 2 * hz * hz
    for k in range(4):
        if layout == "per_submap":
            outputs = [(i, scan_sequence(corr, cis(i, k), k)) for i in range(len(cells))]
        else:
            visits = scan_dir(torch.arange(side * side).view(1, 1, side, side), k)[0, 0].tolist()
            y = scan_sequence(corr, torch.cat([cis(i, k) for i in visits], dim=2), k)
            outputs = [(i, y[:, :, n * chunk:(n + 1) * chunk]) for n, i in enumerate(visits)]
        for i, y in outputs:
            x_hat[i] += unscan_dir(y[:, :, m.shape[2] + 1::2], k, hz) / 4               # x-hat_i of direction k
    out = torch.zeros_like(x)
    count = torch.zeros(1, 1, hx, hx)
    for i, (r, c) in enumerate(cells):
        out[:, :, r:r + hz, c:c + hz] += x_hat[i]
        count[:, :, r:r + hz, c:c + hz] += 1
    return out / count


def corr_inputs(config, seed=4, batch=2):
    gen = torch.Generator().manual_seed(seed)
    D = config.inner
    x = torch.randn(batch, D, config.search_feat, config.search_feat, generator=gen)
    z = torch.randn(batch, D, config.template_feat ** 2, generator=gen)
    m = torch.randn(batch, D, config.motion_tokens, generator=gen)
    return x, z, m


@pytest.mark.parametrize("layout", ["global", "per_submap"])
def test_ssmx_corr_equals_naive_construction(layout):
    config = tiny(scan_backend="reference", xcorr_scan=layout)
    corr = SSMXCorr(config)
    x, z, m = corr_inputs(config)
    with torch.no_grad():
        fast = corr(x, z, m)
        naive = naive_ssmx_corr(corr, x, z, m, layout)
    torch.testing.assert_close(fast, naive, rtol=1e-4, atol=1e-5)
    assert config.scan_sequences == ((4, 9 * config.sequence_length) if layout == "global"
                                     else (9 * 4, config.sequence_length))


def test_global_sequence_is_the_paper_cis_of_every_submap_back_to_back():
    """Paper Fig. 3 with z, x_i 4 x 4 and two motion tokens, on a 2 x 2 grid of submaps: each direction is
    CIS(z, x_i, m) of the 4 x 4 example for every submap in turn, m first in every chunk."""
    from needle.perception.model.cis import global_sequences, pixel_orders

    names = ["m1", "m2"] + [f"z{p + 1}" for p in range(16)] + \
            [f"x{i + 1}_{p + 1}" for i in range(4) for p in range(16)]
    rows = [" ".join(names[t] for t in row) for row in global_sequences("cis", 2, 4, 2).tolist()]
    raster = list(range(1, 17))
    column = [r * 4 + c + 1 for c in range(4) for r in range(4)]

    def cis(i, order):
        return "m1 m2 " + " ".join(f"z{p} x{i}_{p}" for p in order)

    assert rows[0] == " ".join(cis(i, raster) for i in (1, 2, 3, 4))                  # submaps row-major
    assert rows[1] == " ".join(cis(i, column) for i in (1, 3, 2, 4))                  # column-major
    assert rows[2] == " ".join(cis(i, raster[::-1]) for i in (4, 3, 2, 1))            # reversed
    assert rows[3] == " ".join(cis(i, column[::-1]) for i in (4, 2, 3, 1))
    assert rows[0].startswith("m1 m2 z1 x1_1 z2 x1_2") and rows[3].startswith("m1 m2 z16 x4_16 z12 x4_12")
    assert pixel_orders(2, 2)[1] == [0, 2, 1, 3]


def per_direction_x_hat(corr: SSMXCorr, x, z, m):
    """(K, n, B, D, P): each direction's x-hat_i, read from the scan's output through the inverse scan."""
    captured = {}
    handle = corr.scan.register_forward_hook(lambda mod, args, out: captured.setdefault("y", out))
    with torch.no_grad():
        corr(x, z, m)
    handle.remove()
    S, K, L = corr.pool_index.shape
    batch, P = x.shape[0], corr.pixels
    n = ((corr.hx - corr.hz) // (corr.hz // 2) + 1) ** 2
    y = captured["y"].view(batch, S, K, corr.D, L)
    if S == 1:      # global: x_positions (K, n P), submap-major
        per = torch.stack([y[:, 0, k][..., corr.x_positions[k]] for k in range(K)])      # (K, B, D, n P)
        return per.view(K, batch, corr.D, n, P).permute(0, 3, 1, 2, 4)
    return torch.stack([y[:, :, k][..., corr.x_positions[k]] for k in range(K)]).permute(0, 2, 1, 3, 4)


def test_a_change_in_one_submap_reaches_the_others_along_the_scan_and_not_per_submap():
    """A cell of the top-left corner lies in submap 0 only, one of the bottom-right corner in submap n-1
    only. Globally the state carries it forward: directions 0 / 1 (which visit submap 0 first) carry a
    top-left change to every later submap, and directions 2 / 3 carry a bottom-right change to every
    earlier one, while a direction never reaches back against its own order. Per submap it reaches no
    other submap at all (exactly 0.0)."""
    for layout in ("global", "per_submap"):
        config = tiny(xcorr_scan=layout)
        corr = SSMXCorr(config)
        x, z, m = corr_inputs(config, batch=1)
        base = per_direction_x_hat(corr, x, z, m)
        for corner, forward in (((0, 0), (0, 1)), ((-1, -1), (2, 3))):
            changed = x.clone()
            changed[:, :, corner[0], corner[1]] += 3.0
            j = 0 if corner == (0, 0) else base.shape[1] - 1
            reach = (per_direction_x_hat(corr, changed, z, m) - base).abs().amax(dim=(2, 3, 4))   # (K, n)
            assert (reach[:, j] > 0).all()                                  # its own submap, every direction
            others = torch.cat([reach[:, :j], reach[:, j + 1:]], dim=1)
            for k in range(4):
                if layout == "global" and k in forward:
                    assert (others[k] > 1e-7).all(), (layout, corner, k, others[k])
                else:
                    assert (others[k] == 0.0).all(), (layout, corner, k, others[k])
        # and through the whole SSMX-Corr: the bottom-right output moves with a top-left input only globally
        changed = x.clone()
        changed[:, :, 0, 0] += 3.0
        with torch.no_grad():
            far = (corr(changed, z, m) - corr(x, z, m))[..., -1, -1].abs().max()
        assert (far > 1e-7) if layout == "global" else (far == 0.0)


def test_v2_global_is_one_sequence_m_z_x_over_the_whole_search_map():
    config = tiny("v2", scan_backend="reference")
    corr = SSMXCorr(config)
    P, hx = config.template_feat ** 2, config.search_feat
    assert corr.K == 1 and corr.pool_index.shape == (1, 1, config.motion_tokens + P + hx * hx)
    assert config.scan_sequences == (1, config.motion_tokens + P + hx * hx)
    x, z, m = corr_inputs(config)
    with torch.no_grad():
        y = scan_sequence(corr, torch.cat([m, z, x.flatten(2)], dim=2), 0)
        torch.testing.assert_close(corr(x, z, m), y[:, :, config.motion_tokens + P:].view_as(x),
                                   rtol=1e-5, atol=1e-6)
    per_submap = SSMXCorr(tiny("v2", xcorr_scan="per_submap"))        # the older form: [m, z, x_i] per submap
    assert per_submap.pool_index.shape == (9, 1, config.sequence_length)


@pytest.mark.parametrize("layout", ["global", "per_submap"])
def test_ssmx_corr_cpu_kernel_and_reference_backends_agree(layout):
    model_ref = build_model(tiny(scan_backend="reference", xcorr_scan=layout))
    model_cpu = build_model(tiny(scan_backend="cpu", xcorr_scan=layout))
    model_cpu.load_state_dict(model_ref.state_dict())
    args = inputs(model_ref.config)
    for key, value in run(model_ref, *args).items():
        torch.testing.assert_close(run(model_cpu, *args)[key], value, rtol=1e-4, atol=1e-5)


@pytest.mark.cuda
def test_ssmx_corr_cuda_kernel_and_reference_agree_on_the_global_layout():
    from needle.perception.scan import cuda
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    if not cuda.available():
        pytest.skip("mamba_ssm not installed")
    config = tiny(scan_backend="reference")
    corr_ref = SSMXCorr(config).cuda()
    corr_cuda = SSMXCorr(tiny(scan_backend="cuda")).cuda()
    corr_cuda.load_state_dict(corr_ref.state_dict())
    x, z, m = (t.cuda() for t in corr_inputs(config))
    with torch.no_grad():
        torch.testing.assert_close(corr_cuda(x, z, m), corr_ref(x, z, m), rtol=1e-4, atol=1e-5)


FIXTURES = Path(__file__).parent / "fixtures"
FIXTURE = FIXTURES / "per_submap_outputs.pt"


def test_pre_global_checkpoints_load_as_per_submap_and_give_the_old_outputs():
    """The fixture holds the head maps of the lite / lite_v4 checkpoints shipped before the global layout
    existed (kept as fixtures/pre_global_*.pt; the shipped lite.pt is now a global model), computed by the
    code of that time (torch 1 thread, seed 13 inputs). Their stored configs have no xcorr_scan: they
    load as per_submap and must reproduce those maps. The tolerance is float32
    rounding only: the numba kernel is compiled with fast-math, so another CPU may differ in the last
    bits, while any change of layout moves the maps by orders of magnitude more."""
    from needle.perception.checkpoint import load_model

    expected = torch.load(FIXTURE, weights_only=True)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name in ("lite", "lite_v4"):
            for backend in ("cpu", "reference"):
                model, _ = load_model(FIXTURES / f"pre_global_{name}.pt", {"scan_backend": backend})
                assert model.config.xcorr_scan == "per_submap"
                c = model.config
                gen = torch.Generator().manual_seed(13)
                template = torch.rand(1, 1, c.template_size, c.template_size, generator=gen)
                search = torch.rand(1, 1, c.search_size, c.search_size, generator=gen)
                motion = torch.randn(1, c.motion_length, 2, generator=gen) * 3
                for key, value in run(model, template, search, motion).items():
                    torch.testing.assert_close(value, expected[f"{name}/{backend}/{key}"], rtol=1e-6, atol=1e-7,
                                               msg=f"{name}/{backend}/{key}")
    finally:
        torch.set_num_threads(previous)


def test_new_configs_are_global_and_a_saved_global_model_stays_global(tmp_path):
    from needle.perception.checkpoint import load_model, read_checkpoint, save_checkpoint

    assert preset("lite").xcorr_scan == "global" and preset("paper").xcorr_scan == "global"
    model = build_model(tiny())
    path = save_checkpoint(tmp_path / "global.pt", model)
    config, _, _ = read_checkpoint(path)
    assert config.xcorr_scan == "global"
    loaded, _ = load_model(path)
    args = inputs(tiny())
    assert torch.equal(run(loaded, *args)["score"], run(model, *args)["score"])
    with pytest.raises(ConfigError, match="xcorr_scan"):
        tiny(xcorr_scan="diagonal")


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
    torch.manual_seed(0)
    base = build_model(tiny())
    changed = build_model(tiny(variant))
    assert changed.heads[0].corr.pool_index.tolist() != base.heads[0].corr.pool_index.tolist()
    if variant == "v1":   # same parameter shapes: the same weights give different outputs
        changed.load_state_dict(base.state_dict())
        x, z, m = corr_inputs(tiny())
        with torch.no_grad():
            assert (base.heads[0].corr(x, z, m) - changed.heads[0].corr(x, z, m)).abs().max() > 1e-3
    else:                 # v2: one direction, one set of SSM parameters
        assert changed.heads[0].corr.K == 1 and changed.heads[0].corr.A_log.shape[0] == tiny().inner
    args = inputs(tiny())
    # end to end the random-init heads damp the difference (~1e-5 on scores ~2); float noise is ~1e-7
    assert (run(base, *args)["score"] - run(changed, *args)["score"]).abs().max() > 1e-6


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
        assert model.heads[0].corr.pool_index.shape[2] == 9 * (length // 2 + 2 * config.template_feat ** 2)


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
