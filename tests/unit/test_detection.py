"""The detector: targets on the BEV grid, the loss, decoding + rotated NMS, and a tiny
network that learns one scene's boxes (the whole chain, end to end)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.box_concordance import Boxes, box_iou
from models.checkpoint import Checkpoint
from models.dataset import collate, prepare_window
from models.detection_loss import detection_loss, stack_targets
from models.detection_targets import BoxSet, box_targets, gaussian_radius, points_in_boxes
from models.networks import NetworkConfig, build_network
from models.networks.config import BackboneConfig, EncoderConfig
from models.networks.detection_head import ConcordDetNet, Detections, decode, rotated_nms
from models.sequence import Window

BB = BackboneConfig(
    cell_size=0.5, extent=16.0, channels=(16, 24), point_channels=16, head_channels=8
)
CFG = NetworkConfig(
    name="concord_det",
    num_classes=3,
    backbone=BB,
    encoder=EncoderConfig(channels=(16,), voxel_size=0.3),
)


def boxes(*rows: tuple[float, float, float, float, float, float, float, int, float]) -> BoxSet:
    a = np.array(rows, dtype=np.float64).reshape(-1, 9)
    return BoxSet(
        a[:, :3], a[:, 3:6], a[:, 6], a[:, 7].astype(np.int64), a[:, 8].astype(np.float32)
    )


SCENE = boxes(
    (5.3, 2.1, -0.9, 4.2, 1.8, 1.5, 0.4, 0, 1.0),  # a car
    (-6.2, -3.7, -0.8, 0.6, 0.6, 1.7, 0.0, 1, 0.6),  # a pedestrian, pseudo-label c = 0.6
)


def surface_points(b: BoxSet, per_box: int, rng: np.random.Generator) -> np.ndarray:
    """Points filling each box (a stand-in for a scan's hits) plus a ground plane."""
    pts = []
    for m in range(len(b)):
        u = rng.uniform(-0.5, 0.5, (per_box, 3)) * b.size[m]
        c, s = math.cos(b.yaw[m]), math.sin(b.yaw[m])
        xy = np.c_[c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]]
        pts.append(np.c_[xy + b.center[m, :2], u[:, 2] + b.center[m, 2]])
    ground = np.c_[rng.uniform(-15, 15, (3000, 2)), np.full(3000, -1.7)]
    xyz = np.concatenate([*pts, ground])
    return np.c_[xyz, np.full(len(xyz), 0.5)].astype(np.float32)


# ---------------------------------------------------------------------------- targets
def test_gaussian_radius_is_centernets() -> None:
    # CenterNet/CenterPoint's formula (their third case is the smallest here)
    assert gaussian_radius(np.array([10.0]), np.array([10.0]), 0.7)[0] == pytest.approx(
        (-28 + math.sqrt(28**2 + 4 * 2.8 * 30)) / 2
    )


def test_targets_peak_regression_and_weights() -> None:
    pts = surface_points(SCENE, 200, np.random.default_rng(0))
    t = box_targets(SCENE, pts, BB, num_classes=2)
    G = BB.grid
    assert t.heatmap.shape == (2, G, G) and t.care.min() == 1.0
    ix, iy = int((5.3 + 16) / 0.5), int((2.1 + 16) / 0.5)
    assert t.heatmap[0, iy, ix] == 1.0 and t.heatmap[0].max() == 1.0
    assert 0 < t.heatmap[0, iy, ix + 1] < 1  # the Gaussian around it
    assert (t.heatmap == 1.0).sum() == 2
    assert t.peak_weight[1][t.heatmap[1] == 1.0].tolist() == [pytest.approx(0.6)]
    car = int(np.flatnonzero(t.label == 0)[0])
    assert t.index[car] == iy * G + ix
    np.testing.assert_allclose(
        t.reg[car, :2], [(5.3 + 16) / 0.5 - ix, (2.1 + 16) / 0.5 - iy], atol=1e-5
    )
    np.testing.assert_allclose(t.reg[car, 2:6], [-0.9, *np.log([4.2, 1.8, 1.5])], atol=1e-6)
    np.testing.assert_allclose(t.reg[car, 6:], [math.sin(0.4), math.cos(0.4)], atol=1e-6)
    assert sorted(t.weight.tolist()) == [pytest.approx(0.6), 1.0]


def test_boxes_without_a_point_or_off_the_grid_are_not_targets() -> None:
    only_car = surface_points(SCENE.take(np.array([0])), 200, np.random.default_rng(1))
    assert points_in_boxes(only_car, SCENE).tolist()[1] == 0
    t = box_targets(SCENE, only_car, BB, num_classes=2)
    assert t.label.tolist() == [0] and t.heatmap[1].max() == 0.0
    far = boxes((30.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.0, 0, 1.0))
    t = box_targets(far, surface_points(far, 100, np.random.default_rng(2)), BB, num_classes=2)
    assert len(t.label) == 0


def test_dont_care_regions_mask_the_heatmap_but_not_kept_peaks() -> None:
    pts = surface_points(SCENE, 200, np.random.default_rng(3))
    dropped = boxes(
        (0.0, 8.0, -0.9, 4.0, 2.0, 1.5, math.pi / 2, 0, 0.2),
        (5.3, 2.1, -0.9, 4.0, 2.0, 1.5, 0.0, 0, 0.3),
    )  # the 2nd covers the car
    t = box_targets(SCENE, pts, BB, num_classes=2, dont_care=dropped)
    G = BB.grid
    cy, cx = int((8.0 + 16) / 0.5), int(16 / 0.5)
    assert t.care[cy, cx] == 0.0 and t.care[cy + 3, cx] == 0.0  # along its length (y)
    assert t.care[cy, cx + 4] == 1.0  # beyond its width
    ix, iy = int((5.3 + 16) / 0.5), int((2.1 + 16) / 0.5)
    assert t.care[iy, ix] == 1.0 and t.care[iy, ix + 1] == 0.0
    assert 0 < (t.care == 0).sum() < G * G / 10


def test_a_pseudo_labeled_frames_background_weighs_less() -> None:
    from pathlib import Path

    from models.detection_training import DetectionDataset, DetectionRef
    from models.errors import DataError

    pts = surface_points(SCENE, 200, np.random.default_rng(5))
    n = len(pts)
    w = Window(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))
    prep = prepare_window(w, CFG)
    dropped = boxes((0.0, 8.0, -0.9, 4.0, 2.0, 1.5, 0.0, 0, 0.2))
    human, pseudo = DetectionRef(Path("s"), 0), DetectionRef(Path("s"), 0, Path("pl.txt"), 0.5)
    ds = DetectionDataset([human, pseudo], CFG, ("Car", "Pedestrian"), pseudo_background=0.25)
    t_human, t_pseudo = ds.targets(0, prep, SCENE, dropped), ds.targets(1, prep, SCENE, dropped)
    cy, cx = int((8.0 + 16) / 0.5), int(16 / 0.5)
    assert t_human.care[2, 2] == 1.0 and t_pseudo.care[2, 2] == 0.25
    assert t_human.care[cy, cx] == t_pseudo.care[cy, cx] == 0.0  # don't care stays 0
    np.testing.assert_array_equal(t_human.heatmap, t_pseudo.heatmap)
    # a false positive on the background costs a quarter as much in the pseudo-labeled frame
    G = BB.grid
    costs = []
    for t in (t_human, t_pseudo):
        st = stack_targets([t])
        good = _perfect_outputs(st, G)
        fp = {k: v.clone() for k, v in good.items()}
        fp["heatmap"][0, 0, 2, 2] = 8.0
        costs.append(float(detection_loss(fp, st)[0]) - float(detection_loss(good, st)[0]))
    assert costs[1] == pytest.approx(0.25 * costs[0], rel=1e-3)
    with pytest.raises(DataError, match="background"):
        box_targets(SCENE, pts, BB, 2, background=1.5)


# ---------------------------------------------------------------------------- loss
def _perfect_outputs(t_stack: dict[str, torch.Tensor], G: int) -> dict[str, torch.Tensor]:
    y = t_stack["heatmap"].clamp(1e-4, 1 - 1e-4)
    reg = torch.zeros(y.shape[0], 8, G, G)
    b, idx = t_stack["batch"], t_stack["index"]
    reg[b, :, idx // G, idx % G] = t_stack["reg"]
    return {"heatmap": torch.logit(y), "reg": reg}


def test_loss_is_small_at_the_target_and_ignores_dont_care_cells() -> None:
    pts = surface_points(SCENE, 200, np.random.default_rng(4))
    dropped = boxes((0.0, 8.0, -0.9, 4.0, 2.0, 1.5, 0.0, 0, 0.2))
    t = stack_targets([box_targets(SCENE, pts, BB, 2, dropped)])
    G = BB.grid
    good = _perfect_outputs(t, G)
    low, parts = detection_loss(good, t)
    assert parts["reg"] == pytest.approx(0.0, abs=1e-6)
    bad = {"heatmap": torch.zeros(1, 2, G, G), "reg": torch.zeros(1, 8, G, G)}
    high, _ = detection_loss(bad, t)
    assert float(low) < 0.05 * float(high)
    # a confident false positive inside the don't-care box costs nothing; outside it does
    cy, cx = int((8.0 + 16) / 0.5), int(16 / 0.5)
    inside = {k: v.clone() for k, v in good.items()}
    inside["heatmap"][0, 0, cy, cx] = 8.0
    assert float(detection_loss(inside, t)[0]) == pytest.approx(float(low), rel=1e-6)
    outside = {k: v.clone() for k, v in good.items()}
    outside["heatmap"][0, 0, 2, 2] = 8.0
    assert float(detection_loss(outside, t)[0]) > float(low) + 1.0


def test_regression_error_is_weighted_by_confidence() -> None:
    pts = surface_points(SCENE, 200, np.random.default_rng(5))
    t = stack_targets([box_targets(SCENE, pts, BB, 2)])
    G = BB.grid
    errs = []
    for cls in (0, 1):  # shift the z of one box by 1 m
        out = _perfect_outputs(t, G)
        m = int(np.flatnonzero(t["label"].numpy() == cls)[0])
        i = int(t["index"][m])
        out["reg"][0, 2, i // G, i % G] += 1.0
        errs.append(detection_loss(out, t)[1]["reg"])
    assert errs[0] == pytest.approx(1.0 / 1.6) and errs[1] == pytest.approx(0.6 / 1.6)


# ---------------------------------------------------------------------------- decoding
def test_decoding_perfect_outputs_gives_the_boxes_back() -> None:
    pts = surface_points(SCENE, 200, np.random.default_rng(6))
    t = stack_targets([box_targets(SCENE, pts, BB, 2)])
    dets = rotated_nms(decode(_perfect_outputs(t, BB.grid), BB)[0])
    assert len(dets) == 2
    for m in range(2):
        j = int(np.argmin(np.linalg.norm(dets.center - SCENE.center[m], axis=1)))
        np.testing.assert_allclose(dets.center[j], SCENE.center[m], atol=1e-4)
        np.testing.assert_allclose(dets.size[j], SCENE.size[m], atol=1e-4)
        assert math.cos(dets.yaw[j] - SCENE.yaw[m]) == pytest.approx(1.0)
        assert dets.label[j] == SCENE.label[m] and dets.score[j] == pytest.approx(1.0, abs=1e-3)


def test_rotated_nms_keeps_the_strongest_of_overlapping_boxes() -> None:
    c = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.0, 0.2, 0], [5.0, 0, 0]])
    s = np.array([[4.0, 1.8, 1.5]] * 4)
    dets = Detections(
        c,
        s,
        np.array([0.0, 0.0, math.pi, 0.0]),
        np.array([0.5, 0.9, 0.7, 0.4], np.float32),
        np.zeros(4, np.int64),
        np.array([[0.5], [0.9], [0.7], [0.4]], np.float32),
    )
    kept = rotated_nms(dets, iou_threshold=0.2)
    assert kept.score.tolist() == pytest.approx([0.9, 0.4])
    assert len(rotated_nms(dets, iou_threshold=0.95)) == 4


# ---------------------------------------------------------------------------- network
def test_registered_network_has_the_head_shapes() -> None:
    net = build_network(CFG)
    assert isinstance(net, ConcordDetNet)
    pts = surface_points(SCENE, 100, np.random.default_rng(7))
    n = len(pts)
    w = Window(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))
    batch = collate([prepare_window(w, CFG), prepare_window(w, CFG)])
    with torch.no_grad():
        out = net(batch.inp)
    G = BB.grid
    assert out["heatmap"].shape == (2, 2, G, G) and out["reg"].shape == (2, 8, G, G)
    assert float(torch.sigmoid(out["heatmap"]).mean()) == pytest.approx(0.1, abs=0.05)


def test_the_bev_path_gives_the_boxes_of_the_full_backbone_forward() -> None:
    """The detector reads the U-Net's map without running the backbone's per-point head;
    its outputs, decoded boxes and head gradients equal those read from the map of the
    backbone's whole forward pass (what a forward hook on the U-Net sees)."""
    torch.manual_seed(3)
    net = build_network(CFG)
    assert isinstance(net, ConcordDetNet)
    pts = surface_points(SCENE, 100, np.random.default_rng(5))
    n = len(pts)
    w = Window(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))
    inp = collate([prepare_window(w, CFG)]).inp
    seen: list[torch.Tensor] = []
    hook = net.backbone.unet.register_forward_hook(lambda _m, _i, out: seen.append(out))
    try:
        net.backbone(inp, net.encoder(inp))  # the whole backbone, point head included
    finally:
        hook.remove()
    ref = net.head(seen[0])
    out = net(inp)
    for k in ("heatmap", "reg"):
        assert torch.equal(out[k], ref[k])
    a, b = decode(out, BB, score_threshold=0.0)[0], decode(ref, BB, score_threshold=0.0)[0]
    assert len(a) == 100
    for f in ("center", "size", "yaw", "score", "label", "probs"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    grads = []
    for o in (out, ref):
        net.zero_grad()
        (o["heatmap"].sum() + o["reg"].square().sum()).backward(retain_graph=True)
        grads.append([p.grad.clone() for p in net.head.parameters() if p.grad is not None])
    assert all(torch.equal(x, y) for x, y in zip(*grads, strict=True))


def test_a_tiny_detector_learns_one_scene() -> None:
    bb = BB.model_copy(update={"extent": 8.0})  # 32 x 32 cells: both boxes, fast steps
    cfg = CFG.model_copy(update={"backbone": bb})
    torch.manual_seed(0)
    pts = surface_points(SCENE, 300, np.random.default_rng(8))
    pts = pts[(np.abs(pts[:, :2]) < 8).all(axis=1)]
    n = len(pts)
    w = Window(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))
    batch = collate([prepare_window(w, cfg)])
    target = stack_targets([box_targets(SCENE, pts, bb, 2)])
    net = build_network(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is faster on a shared machine
    try:
        losses = []
        for _ in range(80):
            loss, _ = detection_loss(net(batch.inp), target)
            losses.append(float(loss.detach()))
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            dets = rotated_nms(decode(net(batch.inp), bb, score_threshold=0.3)[0])
    finally:
        torch.set_num_threads(threads)
    assert losses[-1] < 0.1 * losses[0]
    assert len(dets) == len(SCENE)  # no false positive above 0.3
    found = Boxes(dets.center, dets.size, dets.yaw, np.ones((len(dets), 1), np.float32))
    for m in range(len(SCENE)):
        one = Boxes(
            SCENE.center[m : m + 1],
            SCENE.size[m : m + 1],
            SCENE.yaw[m : m + 1],
            np.ones((1, 1), np.float32),
        )
        ious = box_iou(one, found)
        best = int(np.argmax(ious))
        assert ious[best] > 0.5 and dets.label[best] == SCENE.label[m]


def test_box_fusion_methods() -> None:
    from models.detection_inference import fuse

    def dets(x: float, probs: list[float]) -> Detections:
        p = np.array([probs], np.float32)
        return Detections(
            np.array([[x, 0.0, 0.0]]),
            np.array([[4.0, 1.8, 1.5]]),
            np.zeros(1),
            p.max(axis=1),
            p.argmax(axis=1).astype(np.int64),
            p,
        )

    none = Detections(
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, np.float32),
        np.zeros(0, np.int64),
        np.zeros((0, 2), np.float32),
    )
    a, b = dets(0.0, [0.9, 0.1]), dets(0.2, [0.2, 0.8])
    pl, _ = fuse([a, b], "concordance", lam=0.1, theta=0.5)
    assert (pl.label.tolist(), pl.confidence.tolist()) == ([0], [pytest.approx(0.9)])
    pl, _ = fuse([a, b], "ensemble", theta=0.5)
    assert pl.label.tolist() == [0] and pl.confidence.tolist() == [pytest.approx(0.55)]
    assert pl.votes.tolist() == [1] and pl.kept.tolist() == [True]
    pl, _ = fuse([a, none], "ensemble", theta=0.5)  # the missing teacher adds zeros
    assert pl.confidence.tolist() == [pytest.approx(0.45)] and pl.kept.tolist() == [False]
    pl, _ = fuse([a, b], "ct", theta=0.5, ct_teacher=1)
    assert (pl.label.tolist(), pl.confidence.tolist()) == ([1], [pytest.approx(0.8)])


def untrained_checkpoint(**metrics: float | None) -> Checkpoint:
    """A detector checkpoint of ``CFG`` with seed-0 initial weights and ``metrics``."""
    from models.detection_training import detection_classmap, detection_network

    net_cfg = detection_network(CFG)
    torch.manual_seed(0)
    state = build_network(net_cfg).state_dict()
    return Checkpoint(net_cfg, detection_classmap().to_yaml(), state, metrics=dict(metrics))


def test_a_lower_decode_score_adds_only_fainter_boxes() -> None:
    from models.detection_inference import DetectionPredictor
    from models.errors import DataError

    ckpt = untrained_checkpoint()  # an untrained head: many faint peaks
    pts = surface_points(SCENE, 200, np.random.default_rng(3))
    every = DetectionPredictor(ckpt, "cpu", 0.0).predict_scan(pts)
    lo, hi = (float(q) for q in np.quantile(every.score, [0.3, 0.7]))
    by = {s: DetectionPredictor(ckpt, "cpu", s).predict_scan(pts) for s in (lo, hi)}
    assert len(every) > len(by[lo]) > len(by[hi]) > 0
    # greedy NMS is strongest first, so the fainter peaks change no stronger box
    for s, dets in by.items():
        keep = every.score >= s
        np.testing.assert_array_equal(dets.score, every.score[keep])
        np.testing.assert_array_equal(dets.center, every.center[keep])
    with pytest.raises(DataError, match="score_threshold"):
        DetectionPredictor(ckpt, "cpu", 1.0)


def test_ct_takes_the_teacher_with_the_best_validation_argoverse_map() -> None:
    from models.detection_inference import DetectionPredictor, best_detector

    def teacher(**metrics: float | None) -> DetectionPredictor:
        return DetectionPredictor(untrained_checkpoint(**metrics), "cpu")

    # KITTI's 3D mAP would pick the first; it is noise at these values
    ranked = [teacher(val_map_3d_moderate=9e-5, val_map_av2=0.11),
              teacher(val_map_3d_moderate=3e-5, val_map_av2=0.12),
              teacher(val_map_3d_moderate=None, val_map_av2=None)]  # fmt: skip
    assert best_detector(ranked) == 1
    assert best_detector([teacher(), teacher()]) == 0  # nothing validated: the first


@pytest.mark.parametrize("seed", range(4))
def test_augmentation_moves_the_boxes_with_the_points(seed: int) -> None:
    from models.dataset import AugmentConfig, augment_with_transform
    from models.detection_training import moved

    pts = surface_points(SCENE, 200, np.random.default_rng(9))
    n = len(pts)
    w = Window(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))
    prep = prepare_window(w, CFG)
    aug = AugmentConfig(jitter=0.0, scale=(0.9, 1.1))
    out, rot = augment_with_transform(prep, aug, np.random.default_rng(seed))
    b = moved(SCENE, rot)
    # the boxes grow a hair so that points on a face stay inside after float32 round-off
    tight = BoxSet(b.center, b.size * (1 + 1e-5), b.yaw, b.label, b.weight)
    assert (
        points_in_boxes(out.points, tight).tolist() == points_in_boxes(prep.points, SCENE).tolist()
    )
    # rot = s Rz(angle) [diag(1, -1, 1) if mirrored]: its first column is s (cos, sin, 0)
    mirror = np.linalg.det(rot) < 0
    angle = math.atan2(rot[1, 0], rot[0, 0])
    want = (-SCENE.yaw if mirror else SCENE.yaw) + angle
    np.testing.assert_allclose(np.cos(b.yaw - want), 1.0, atol=1e-6)
