"""Networks: registry, shapes, masking of the ignore class, encoder and neighbour search."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.dataset import collate, prepare_window, select_offsets
from models.neighbors import gather_neighbors, voxel_subsample
from models.networks import NetworkConfig, build_network
from models.networks.registry import count_parameters
from models.sequence import Window
from tests.unit.engine_data import tiny_network


def _window(
    rng: np.random.Generator, n: int = 300, offsets: tuple[int, ...] = (-1, 0, 1)
) -> Window:
    pts = np.concatenate([rng.uniform(-10, 10, (n, 4)).astype(np.float32) for _ in offsets])
    t = np.repeat(np.array(offsets, np.int16), n)
    return Window(0, pts, t, t.astype(np.int32), None, np.zeros(len(t), bool))


def test_build_by_name_and_config_roundtrip() -> None:
    cfg = tiny_network(past=2, future=1)
    again = NetworkConfig.model_validate_json(cfg.model_dump_json())
    assert again == cfg and again.window_name == "-2:1" and again.offsets == [-2, -1, 0, 1]
    net = build_network(again)
    assert count_parameters(net) > 0
    with pytest.raises(ValueError, match="unknown network"):
        build_network(cfg.model_copy(update={"name": "nope"}))


def test_forward_shapes_and_ignore_never_predicted() -> None:
    rng = np.random.default_rng(0)
    cfg = tiny_network(past=1, future=1)
    net = build_network(cfg).eval()
    prep = prepare_window(_window(rng), cfg)
    logits = net(collate([prep]).inp)
    assert logits.shape == (300, cfg.num_classes) and logits.dtype == torch.float32
    assert (logits.argmax(1) != 0).all()
    assert torch.softmax(logits, 1)[:, 0].max() < 1e-6


def test_backward_reaches_encoder_and_backbone() -> None:
    rng = np.random.default_rng(1)
    cfg = tiny_network(past=1, future=1)
    net = build_network(cfg).train()
    batch = collate([prepare_window(_window(rng), cfg), prepare_window(_window(rng, 200), cfg)])
    net(batch.inp).logsumexp(1).mean().backward()
    enc = next(net.encoder.parameters())
    assert enc.grad is not None and enc.grad.abs().sum() > 0


def test_batched_forward_equals_single() -> None:
    rng = np.random.default_rng(2)
    cfg = tiny_network(past=1, future=0)
    net = build_network(cfg).eval()
    a, b = (
        prepare_window(_window(rng, 250, (-1, 0)), cfg),
        prepare_window(_window(rng, 180, (-1, 0)), cfg),
    )
    with torch.no_grad():
        both = net(collate([a, b]).inp)
        one, two = net(collate([a]).inp), net(collate([b]).inp)
    assert torch.allclose(both, torch.cat([one, two]), atol=1e-5)


def test_window_decides_the_frames_used() -> None:
    """A single-scan network ignores the other frames of a wider window."""
    rng = np.random.default_rng(3)
    cfg = tiny_network()
    w = _window(rng)
    ref_only = Window(
        0, w.points[w.t == 0], w.t[w.t == 0], w.frame[w.t == 0], None, w.labeled[w.t == 0]
    )
    net = build_network(cfg).eval()
    with torch.no_grad():
        wide = net(collate([prepare_window(w, cfg)]).inp)
        narrow = net(collate([prepare_window(ref_only, cfg)]).inp)
    assert torch.allclose(wide, narrow)


def test_voxel_subsample_matches_slow_reference() -> None:
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-3, 3, (500, 3))
    ref, inv = voxel_subsample(xyz, 1.0)
    keys = [tuple(k) for k in np.floor(xyz / 1.0).astype(int)]
    assert len(ref) == len(set(keys))
    for v in range(len(ref)):  # slow reference: centroid of each voxel's points
        members = xyz[inv == v]
        assert len({keys[i] for i in np.flatnonzero(inv == v)}) == 1
        np.testing.assert_allclose(ref[v], members.mean(0), rtol=1e-5, atol=1e-5)


def test_gather_neighbors_matches_brute_force() -> None:
    rng = np.random.default_rng(5)
    pts = rng.uniform(-4, 4, (400, 3)).astype(np.float32)
    t = rng.integers(-2, 1, 400).astype(np.int16)
    ref = rng.uniform(-4, 4, (30, 3)).astype(np.float32)
    offsets, radii, k = [-2, -1, 0], [1.5, 1.2, 1.0], 5
    idx = gather_neighbors(ref, pts, t, offsets, radii, k)
    assert idx.shape == (30, 3, k)
    for r in range(30):
        for s, (dt, rad) in enumerate(zip(offsets, radii, strict=True)):
            cand = np.flatnonzero(t == dt)
            d = np.linalg.norm(pts[cand] - ref[r], axis=1)
            want = cand[np.argsort(d)][:k][np.sort(d)[:k] <= rad]
            got = idx[r, s][idx[r, s] < len(pts)]
            assert sorted(got.tolist()) == sorted(want.tolist())
    assert (idx[:, :, :][idx >= len(pts)] == len(pts)).all()


def test_missing_frame_slot_is_padded_with_own_voxel_point() -> None:
    """A window clipped at a sequence end leaves a frame slot empty; padding is a real point."""
    rng = np.random.default_rng(6)
    cfg = tiny_network(past=2, future=2)
    prep = prepare_window(_window(rng, 100, (-1, 0)), cfg)
    assert (prep.nbr_idx < len(prep.window_xyz)).all()
    assert prep.nbr_idx.shape == (len(prep.ref_xyz), 5 * cfg.encoder.k)


def test_select_offsets_equals_preparing_the_narrow_window() -> None:
    """Teachers share one neighbour search: restricting the wide window changes nothing."""
    rng = np.random.default_rng(7)
    w = _window(rng, 200, (-2, -1, 0, 1, 2))
    wide, narrow = tiny_network(past=2, future=2), tiny_network(past=1, future=0)
    shared = select_offsets(prepare_window(w, wide), wide, narrow)
    own = prepare_window(w, narrow)
    np.testing.assert_array_equal(shared.ref_xyz, own.ref_xyz)
    np.testing.assert_array_equal(shared.window_xyz[shared.nbr_idx], own.window_xyz[own.nbr_idx])
    net = build_network(narrow).eval()
    with torch.no_grad():
        a, b = net(collate([shared]).inp), net(collate([own]).inp)
    assert torch.allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="offsets"):
        select_offsets(own, narrow, wide)


def _far_frame(w: Window, xy: tuple[float, float]) -> Window:
    """``w`` with one more past point at ``xy`` (beyond every neighbour radius)."""
    pt = np.array([[xy[0], xy[1], 0.5, 0.7]], np.float32)
    t = np.concatenate([w.t, np.array([-1], np.int16)])
    return Window(
        0, np.concatenate([w.points, pt]), t, t.astype(np.int32), None, np.zeros(len(t), bool)
    )


def test_window_points_enter_the_bev_grid() -> None:
    """A past point no reference voxel has as a neighbour still changes a teacher's grid
    (its cell's features) unless the window branch is off; outside the grid it is left out."""
    rng = np.random.default_rng(4)
    w = _window(rng, 200, (-1, 0))
    w.points[:, :2] = np.clip(w.points[:, :2], -6, 6)  # everything near the sensor
    far = _far_frame(w, (18.0, -18.0))
    outside = _far_frame(w, (40.0, 3.0))  # beyond the 24 m extent
    cfg = tiny_network(past=1, future=0)
    for channels, changes in ((16, True), (0, False)):
        c = cfg.model_copy(
            update={"backbone": cfg.backbone.model_copy(update={"window_channels": channels})}
        )
        torch.manual_seed(0)
        net = build_network(c).eval()
        with torch.no_grad():
            base = net.bev(collate([prepare_window(w, c)]).inp)
            seen = net.bev(collate([prepare_window(far, c)]).inp)
            left_out = net.bev(collate([prepare_window(outside, c)]).inp)
        g = c.backbone.grid
        assert base.shape == (1, c.backbone.channels[0], g, g)
        assert (not torch.allclose(base, seen)) is changes
        assert torch.allclose(base, left_out)


def test_window_branch_features_and_batches() -> None:
    """Batched windows keep their window points apart; the window MLP reads t and |t|."""
    rng = np.random.default_rng(5)
    cfg = tiny_network(past=1, future=1)
    net = build_network(cfg).eval()
    assert net.backbone.window_mlp[0].in_features == 7
    a = prepare_window(_window(rng, 150), cfg)
    b = prepare_window(_window(rng, 120), cfg)
    batch = collate([a, b]).inp
    assert batch.window_batch.shape == (len(a.window_xyz) + len(b.window_xyz) + 1,)
    assert batch.window_batch[-1] == -1 and (batch.window_batch[: len(a.window_xyz)] == 0).all()
    with torch.no_grad():
        assert torch.allclose(net.bev(batch)[1:], net.bev(collate([b]).inp), atol=1e-5)


def test_networks_saved_before_the_window_branch_load_without_it() -> None:
    from models.networks.config import saved_network_doc

    doc = tiny_network(past=1, future=1).model_dump()
    del doc["backbone"]["window_channels"]
    cfg = NetworkConfig.model_validate(saved_network_doc(doc))
    assert cfg.backbone.window_channels == 0
    assert build_network(cfg).backbone.window_mlp is None


def test_window_time_bins_pool_past_reference_and_future_apart() -> None:
    """With 3 bins a lone past point fills only the past third of its cell's window
    features; with 1 bin the same point fills the cell's only group."""
    rng = np.random.default_rng(6)
    w = _window(rng, 200, (-1, 0))
    w.points[:, :2] = np.clip(w.points[:, :2], -6, 6)
    far = _far_frame(w, (18.0, -18.0))
    base = tiny_network(past=1, future=0)
    for bins in (1, 3):
        c = base.model_copy(
            update={"backbone": base.backbone.model_copy(update={"window_time_bins": bins})}
        )
        torch.manual_seed(0)
        net = build_network(c).eval()
        inp = collate([prepare_window(far, c)]).inp
        with torch.no_grad():
            grid = net.backbone._window_grid(inp)
        wc, g = c.backbone.window_channels, c.backbone.grid
        assert grid.shape == (g * g, bins * wc)
        ij = np.floor((np.array([18.0, -18.0]) + c.backbone.extent) / c.backbone.cell_size)
        cell = grid[int(ij[1]) * g + int(ij[0])].view(bins, wc)
        past = 0
        assert cell[past].abs().sum() > 0
        if bins == 3:  # no reference or future point in that cell
            assert torch.all(cell[1:] == 0)
        assert net(inp).shape[0] == len(inp.points)
