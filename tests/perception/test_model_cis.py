"""Cross-map interleaved scan orders (paper Fig. 3 example), their exact inverse, unfold / fold."""
import torch

from needle.perception.model.cis import fold_submaps, inverse_orders, scan_orders, unfold_submaps


def labelled(orders, motion_tokens=2, pixels=16):
    names = [f"m{i + 1}" for i in range(motion_tokens)] + [f"z{p + 1}" for p in range(pixels)] + \
            [f"x{p + 1}" for p in range(pixels)]
    return [" ".join(names[i] for i in row) for row in orders.tolist()]


def interleave(pixel_numbers):
    return " ".join(f"z{p} x{p}" for p in pixel_numbers)


def test_cis_paper_4x4_example_four_directions_alternating_m_first():
    rows = labelled(scan_orders("cis", 2, 4, 4))
    raster = list(range(1, 17))
    column = [r * 4 + c + 1 for c in range(4) for r in range(4)]
    assert rows[0] == "m1 m2 " + interleave(raster)              # z1 x1 z2 x2 ... z16 x16
    assert rows[1] == "m1 m2 " + interleave(column)              # z1 x1 z5 x5 z9 x9 z13 x13 z2 x2 ...
    assert rows[2] == "m1 m2 " + interleave(raster[::-1])        # z16 x16 z15 x15 ...
    assert rows[3] == "m1 m2 " + interleave(column[::-1])        # z16 x16 z12 x12 z8 x8 z4 x4 z15 ...
    assert rows[1].startswith("m1 m2 z1 x1 z5 x5 z9 x9 z13 x13 z2 x2")
    assert rows[3].startswith("m1 m2 z16 x16 z12 x12 z8 x8 z4 x4 z15 x15")


def test_ablation_orders_v1_blocks_z_m_x_and_v2_plain_concat():
    v1 = labelled(scan_orders("cis_zmx", 2, 4, 4))
    assert len(v1) == 4
    assert v1[0] == " ".join([f"z{p}" for p in range(1, 17)] + ["m1", "m2"] + [f"x{p}" for p in range(1, 17)])
    assert v1[2].startswith("z16 z15")
    v2 = labelled(scan_orders("concat", 2, 4, 4))
    assert v2 == [" ".join(["m1", "m2"] + [f"z{p}" for p in range(1, 17)] + [f"x{p}" for p in range(1, 17)])]


def test_every_order_is_a_permutation_and_the_inverse_is_exact():
    for mode in ("cis", "cis_zmx", "concat"):
        for motion_tokens in (0, 3):
            orders = scan_orders(mode, motion_tokens, 3, 5)
            length = motion_tokens + 2 * 15
            assert orders.shape[1] == length
            inverse = inverse_orders(orders)
            tokens = torch.randn(orders.shape[0], length, 7)
            sequences = torch.stack([tokens[k, orders[k]] for k in range(orders.shape[0])])
            recovered = torch.stack([sequences[k, inverse[k]] for k in range(orders.shape[0])])
            assert torch.equal(recovered, tokens)
            assert torch.equal(torch.sort(orders, dim=1).values, torch.arange(length).expand_as(orders))


def test_unfold_fold_round_trip_and_submap_layout():
    x = torch.randn(2, 3, 16, 16)
    submaps = unfold_submaps(x, 8)                      # stride 4 -> 3 x 3 submaps of 8 x 8
    assert submaps.shape == (2, 9, 3, 64)
    # submap (row 1, col 2) starts at pixel (4, 8)
    assert torch.equal(submaps[:, 1 * 3 + 2].reshape(2, 3, 8, 8), x[:, :, 4:12, 8:16])
    assert torch.allclose(fold_submaps(submaps, 8, 16), x, atol=1e-6)
    # overlaps are averaged: folding constant-per-submap values gives the mean of covering submaps
    const = torch.arange(9.0).view(1, 9, 1, 1).expand(1, 9, 1, 64)
    folded = fold_submaps(const, 8, 16)
    assert folded[0, 0, 0, 0] == 0.0                    # only submap 0 covers the corner
    assert folded[0, 0, 5, 5] == torch.tensor([0.0, 1, 3, 4]).mean()
