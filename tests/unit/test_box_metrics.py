"""Detection AP (KITTI R40 and Argoverse 2): hand-built cases with known answers, a loop-by-loop
reference of both published algorithms on random scenes, and rotated IoU against shapely."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from models.box_concordance import Boxes, paired_iou
from models.box_metrics import (
    DIFFICULTIES,
    KITTI_FOCAL_PX,
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT_PX,
    MIN_OVERLAP,
    argoverse_ap,
    argoverse_distances,
    evaluate_boxes,
    kitti_ap,
)
from models.errors import DataError
from models.formats.boxes import Box3D, BoxArrays, boxes_to_arrays

CAR = (4.0, 1.8, 1.5)


def car(
    x: float = 10.0, y: float = 0.0, yaw: float = 0.1, score: float = 1.0, **kw: object
) -> Box3D:
    return Box3D("Car", (x, y, -0.8), CAR, yaw, score=score, occluded=0, **kw)  # type: ignore[arg-type]


def frames(per_frame: list[list[Box3D]]) -> list[BoxArrays]:
    return [boxes_to_arrays(b) for b in per_frame]


def scene(n: int) -> list[BoxArrays]:
    """``n`` frames with one easy car each (10 m ahead: 108 px tall)."""
    return frames([[car()] for _ in range(n)])


def preds(n: int, **kw: float) -> list[list[Box3D]]:
    """Perfect predictions with distinct descending scores."""
    return [[car(score=1 - i / 1000, **kw)] for i in range(n)]


def both(gt: list[BoxArrays], pr: list[list[Box3D]], **kw: float | None) -> tuple[float, float]:
    """(KITTI 3D AP at easy, Argoverse AP) for cars."""
    res = evaluate_boxes(gt, frames(pr), classes=("Car",), **kw)  # type: ignore[arg-type]
    return res["kitti"]["3d"]["Car"]["easy"], res["argoverse"]["ap"]["Car"]


# ---------------------------------------------------------------------------- known answers
def test_perfect_prediction() -> None:
    k, a = both(scene(41), preds(41))
    assert k == pytest.approx(1.0)
    assert a == pytest.approx(1.0, abs=1e-9)


def test_kitti_r40_needs_41_boxes_to_reach_one() -> None:
    # The official evaluator indexes precision by threshold number, not by recall: with N
    # boxes found perfectly it has min(N, 41) thresholds and the first does not count.
    assert both(scene(1), preds(1))[0] == 0.0
    assert both(scene(40), preds(40))[0] == pytest.approx(39 / 40)
    assert both(scene(1), preds(1))[1] == pytest.approx(1.0, abs=1e-9)


def test_missed_boxes() -> None:
    # 80 boxes, the first 40 found: KITTI keeps 21 thresholds (recall 1/40 apart, every
    # other TP after the second), Argoverse has precision 1 up to recall 0.5 (51 of 101).
    pr = preds(40) + [[] for _ in range(40)]
    k, a = both(scene(80), pr)
    assert k == pytest.approx(20 / 40)
    assert a == pytest.approx(51 / 101, abs=1e-9)
    assert both(scene(5), [[] for _ in range(5)]) == (0.0, 0.0)


def test_duplicate_is_a_false_positive() -> None:
    # A copy of box 0 scored above everything is its TP; the original becomes an FP.
    pr = preds(41)
    pr[0] = [car(score=0.9999), car(score=0.99999)]
    pr[0].reverse()  # file order: the duplicate first (KITTI prefers the first on equal IoU)
    k, a = both(scene(41), pr)
    assert k == pytest.approx(41 / 42)
    assert a == pytest.approx((3 + 98 * 41 / 42) / 101, abs=1e-9)
    # duplicates ranked below every TP change nothing
    low = [[car(score=1 - i / 1000), car(score=0.1)] for i in range(41)]
    assert both(scene(41), low)[0] == pytest.approx(1.0)


def test_yaw_off_by_pi() -> None:
    # the footprint is the same: IoU 1, centre distance 0 -> a TP; only AOE sees it
    pr = preds(41, yaw=0.1 + math.pi)
    k, a = both(scene(41), pr)
    assert k == pytest.approx(1.0)
    assert a == pytest.approx(1.0, abs=1e-9)
    aoe = argoverse_ap(scene(41), frames(pr), classes=("Car",))["aoe"]["Car"]
    assert aoe == pytest.approx(math.pi, abs=1e-9)
    # a quarter turn is no match at 0.7 IoU but still within 0.5 m
    k, a = both(scene(41), preds(41, yaw=0.1 + math.pi / 2))
    assert k == 0.0
    assert a == pytest.approx(1.0, abs=1e-9)


def test_box_outside_the_range() -> None:
    far_gt = Box3D("Car", (60.0, 0.0, -0.8), (4.0, 1.8, 3.2), 0.0, occluded=0)  # 38 px: moderate
    far_fp = car(x=-70.0, score=0.99999)
    gt = frames([[car(), far_gt]] + [[car()] for _ in range(40)])
    pr = preds(41)
    pr[0] = pr[0] + [far_fp]
    inside = evaluate_boxes(gt, frames(pr), classes=("Car",), max_range=50.0)
    assert inside["kitti"]["3d"]["Car"]["moderate"] == pytest.approx(1.0)
    assert inside["argoverse"]["ap"]["Car"] == pytest.approx(1.0, abs=1e-9)
    assert inside["argoverse"]["num_gt"]["Car"] == 41
    everything = evaluate_boxes(gt, frames(pr), classes=("Car",))
    assert everything["argoverse"]["num_gt"]["Car"] == 42
    assert everything["argoverse"]["ap"]["Car"] < 0.98
    assert everything["kitti"]["3d"]["Car"]["moderate"] < 0.98


def test_difficulty_from_occlusion() -> None:
    # 41 visible cars found, 41 partly occluded ones missed: easy ignores the occluded ones
    gt = frames([[car(), Box3D("Car", (0.0, 12.0, -0.8), CAR, 0.0, occluded=1)]] * 41)
    res = kitti_ap(gt, frames(preds(41)), classes=("Car",))
    assert res["num_gt"]["Car"] == {"easy": 41, "moderate": 82, "hard": 82}
    assert res["3d"]["Car"]["easy"] == pytest.approx(1.0)
    assert res["3d"]["Car"]["moderate"] < 0.6
    # a prediction on an ignored box is neither TP nor FP
    pr = [[*p, Box3D("Car", (0.0, 12.0, -0.8), CAR, 0.0, score=0.99999)] for p in preds(41)]
    assert kitti_ap(gt, frames(pr), classes=("Car",))["3d"]["Car"]["easy"] == pytest.approx(1.0)


def test_argoverse_distances_of_one_frame() -> None:
    gt = boxes_to_arrays([car(10.0), car(-10.0)])
    ped = Box3D("Pedestrian", (10.0, 0.0, -0.8), (0.6, 0.6, 1.7), 0.0, score=0.95)
    pr = boxes_to_arrays([
        car(10.3, score=0.5),  # second claimant of the first car: no match
        car(10.0, 0.4, score=0.9),  # first claimant: 0.4 m
        ped,  # no pedestrian in the ground truth
        car(-13.0, score=0.2),  # the second car, 3 m off: a TP at 4 m only
    ])  # fmt: skip
    d = argoverse_distances(gt, pr)
    assert d == pytest.approx([np.inf, 0.4, np.inf, 3.0])
    # the same assignment as the AP: one TP at 0.5 m, two at 4 m, out of 2 cars
    res = argoverse_ap([gt], [pr], classes=("Car",))
    assert res["ap_by_threshold"]["Car"]["0.5"] < res["ap_by_threshold"]["Car"]["4"]
    assert argoverse_distances(gt, pr, classes=("Pedestrian",)).tolist() == [np.inf] * 4


def test_no_ground_truth_is_none_and_skipped_in_the_mean() -> None:
    res = evaluate_boxes(scene(41), frames(preds(41)), classes=("Car", "Pedestrian"))
    assert res["kitti"]["3d"]["Pedestrian"]["easy"] is None
    assert res["kitti"]["map"]["3d"]["easy"] == pytest.approx(1.0)
    assert res["argoverse"]["ap"]["Pedestrian"] is None
    assert res["argoverse"]["map"] == pytest.approx(1.0, abs=1e-9)


def test_frame_counts_must_match() -> None:
    with pytest.raises(DataError, match="2 prediction frames but 3"):
        evaluate_boxes(scene(3), scene(2))


# ---------------------------------------------------------------------------- references
def _kitti_reference(
    gt: list[BoxArrays], pr: list[BoxArrays], cls: str, diff: int, kind: str
) -> float | None:
    """Loop-by-loop transcription of the official evaluator (clean_data, compute_statistics,
    get_thresholds, eval_class) on single frames, without DontCare regions."""
    min_ov = MIN_OVERLAP[cls]

    def height(b: BoxArrays, i: int) -> float:
        return float(KITTI_FOCAL_PX * b.size[i, 2] / math.hypot(*b.center[i, :2]))

    def clean(g: BoxArrays, p: BoxArrays) -> tuple[list[int], list[int]]:
        ig = []
        for i, t in enumerate(g.type):
            valid = 1 if t.lower() == cls else (0 if t.lower() == "van" and cls == "car" else -1)
            bad = (
                g.occluded[i] > MAX_OCCLUSION[diff]
                or g.truncated[i] > MAX_TRUNCATION[diff]
                or height(g, i) <= MIN_HEIGHT_PX[diff]
            )
            ig.append(
                0 if valid == 1 and not bad else (1 if valid == 0 or (bad and valid == 1) else -1)
            )
        idt = []
        for i, t in enumerate(p.type):
            valid = 1 if t.lower() == cls else -1
            idt.append(1 if height(p, i) < MIN_HEIGHT_PX[diff] else (0 if valid == 1 else -1))
        return ig, idt

    def overlaps(g: BoxArrays, p: BoxArrays) -> np.ndarray:
        out = np.zeros((len(p.type), len(g.type)))
        for j in range(len(p.type)):
            for i in range(len(g.type)):
                out[j, i] = _shapely_iou(p, j, g, i, kind)
        return out

    cached = [overlaps(g, p) for g, p in zip(gt, pr, strict=True)]

    def stats(f: int, thresh: float, compute_fp: bool) -> tuple[int, int, int, list[float]]:
        g, p = gt[f], pr[f]
        ig, idt = clean(g, p)
        ov = cached[f]
        assigned = [False] * len(idt)
        tp = fp = fn = 0
        scores = []
        for i in range(len(ig)):
            if ig[i] == -1:
                continue
            det, best, max_ov, ign_assigned = -1, -1e7, 0.0, False
            for j in range(len(idt)):
                if idt[j] == -1 or assigned[j] or p.score[j] < thresh:
                    continue
                o, s = ov[j, i], p.score[j]
                if not compute_fp and o > min_ov and s > best:
                    det, best = j, s
                elif compute_fp and o > min_ov and (o > max_ov or ign_assigned) and idt[j] == 0:
                    max_ov, det, best, ign_assigned = o, j, 1, False
                elif compute_fp and o > min_ov and best == -1e7 and idt[j] == 1:
                    det, best, ign_assigned = j, 1, True
            if best == -1e7 and ig[i] == 0:
                fn += 1
            elif best != -1e7 and (ig[i] == 1 or idt[det] == 1):
                assigned[det] = True
            elif best != -1e7:
                tp += 1
                scores.append(float(p.score[det]))
                assigned[det] = True
        if compute_fp:
            fp = sum(
                1
                for j in range(len(idt))
                if not (assigned[j] or idt[j] != 0 or p.score[j] < thresh)
            )
        return tp, fp, fn, scores

    num_gt = sum(clean(g, p)[0].count(0) for g, p in zip(gt, pr, strict=True))
    if num_gt == 0:
        return None
    scores = sorted((s for f in range(len(gt)) for s in stats(f, 0, False)[3]), reverse=True)
    thresholds, current = [], 0.0
    for i, s in enumerate(scores):
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < len(scores) - 1 else left
        if (right - current) < (current - left) and i < len(scores) - 1:
            continue
        thresholds.append(s)
        current += 1 / 40
    precision = [0.0] * 41
    for k, t in enumerate(thresholds):
        tp = fp = 0
        for f in range(len(gt)):
            a, b, _, _ = stats(f, t, True)
            tp, fp = tp + a, fp + b
        precision[k] = tp / (tp + fp)
    precision = [max(precision[k:]) for k in range(41)]
    return sum(precision[1:]) / 40


def _av2_reference(gt: list[BoxArrays], pr: list[BoxArrays], cls: str, t: float) -> float:
    """av2's accumulate/assign/compute_average_precision with plain loops."""
    ranked: list[tuple[float, bool]] = []
    num_gt = 0
    for g, p in zip(gt, pr, strict=True):
        gi = [i for i, k in enumerate(g.type) if k.lower() == cls]
        num_gt += len(gi)
        di = sorted(
            (j for j, k in enumerate(p.type) if k.lower() == cls), key=lambda j: -p.score[j]
        )[:100]
        claimed: set[int] = set()
        for j in di:
            tp = False
            if gi:
                dists = [float(np.linalg.norm(p.center[j] - g.center[i])) for i in gi]
                best = int(np.argmin(dists))
                if best not in claimed:
                    claimed.add(best)
                    tp = dists[best] < t
            ranked.append((float(p.score[j]), tp))
    ranked.sort(key=lambda r: -r[0])
    tps = np.array([r[1] for r in ranked], dtype=bool)
    if not tps.size:
        return 0.0
    ctp, cfp = np.cumsum(tps), np.cumsum(~tps)
    prec = ctp / (ctp + cfp + 1e-10)
    prec = np.array([prec[k:].max() for k in range(prec.size)])
    return float(np.interp(np.linspace(0, 1, 101), ctp / num_gt, prec, right=0).mean())


def _shapely_iou(a: BoxArrays, i: int, b: BoxArrays, j: int, kind: str) -> float:
    def poly(x: BoxArrays, k: int) -> Polygon:
        c, s = math.cos(x.yaw[k]), math.sin(x.yaw[k])
        hl, hw = x.size[k, 0] / 2, x.size[k, 1] / 2
        pts = [
            (u * c - v * s + x.center[k, 0], u * s + v * c + x.center[k, 1])
            for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
        ]
        return Polygon(pts)

    pa, pb = poly(a, i), poly(b, j)
    inter = pa.intersection(pb).area
    if kind == "bev":
        return float(inter / (pa.area + pb.area - inter))
    za, zb, ha, hb = a.center[i, 2], b.center[j, 2], a.size[i, 2], b.size[j, 2]
    dz = max(0.0, min(za + ha / 2, zb + hb / 2) - max(za - ha / 2, zb - hb / 2))
    vol = inter * dz
    return float(vol / (pa.area * ha + pb.area * hb - vol))


def _random_scene(
    rng: np.random.Generator, n_frames: int
) -> tuple[list[BoxArrays], list[BoxArrays]]:
    types = ["Car", "Pedestrian", "Van"]
    sizes = {"Car": (4.2, 1.8, 1.5), "Pedestrian": (0.6, 0.6, 1.7), "Van": (5.0, 2.0, 2.2)}
    gts, prs = [], []
    for _ in range(n_frames):
        g, p = [], []
        for _ in range(int(rng.integers(0, 6))):
            t = types[int(rng.integers(0, 3))]
            x, y = rng.uniform(-25, 25, 2)
            size = tuple(float(s) for s in np.asarray(sizes[t]) * rng.uniform(0.9, 1.1))
            yaw = float(rng.uniform(-math.pi, math.pi))
            g.append(
                Box3D(
                    t,
                    (float(x), float(y), -0.8),
                    size,
                    yaw,  # type: ignore[arg-type]
                    occluded=int(rng.choice(4, p=[0.6, 0.2, 0.1, 0.1])),
                    truncated=float(rng.choice([0.0, 0.2, 0.4, 0.6], p=[0.7, 0.1, 0.1, 0.1])),
                )
            )
            for _ in range(int(rng.integers(0, 3))):  # 0-2 noisy detections, sometimes mislabeled
                dx, dy, dz = rng.normal(0, [0.15, 0.15, 0.05])
                pt = t if rng.uniform() < 0.8 else types[int(rng.integers(0, 2))]
                p.append(
                    Box3D(
                        pt,
                        (float(x + dx), float(y + dy), float(-0.8 + dz)),
                        size,
                        yaw + float(rng.normal(0, 0.05)),  # type: ignore[arg-type]
                        score=float(rng.uniform()),
                    )
                )
        for _ in range(int(rng.integers(0, 3))):  # pure false positives
            x, y = rng.uniform(-40, 40, 2)
            p.append(
                Box3D(
                    "Car", (float(x), float(y), -0.8), sizes["Car"], 0.0, score=float(rng.uniform())
                )
            )
        gts.append(boxes_to_arrays(g))
        prs.append(boxes_to_arrays(p))
    return gts, prs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kitti_matches_a_loop_reference_on_random_scenes(seed: int) -> None:
    gt, pr = _random_scene(np.random.default_rng(seed), 150)
    res = kitti_ap(gt, pr, classes=("Car", "Pedestrian"))
    for cls in ("car", "pedestrian"):
        for d, name in enumerate(DIFFICULTIES):
            for kind in ("bev", "3d"):
                want = _kitti_reference(gt, pr, cls, d, kind)
                got = res[kind][cls.capitalize()][name]
                assert (got is None) == (want is None)
                if want is not None:
                    assert got == pytest.approx(want, abs=1e-9), (cls, name, kind)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_argoverse_matches_a_loop_reference_on_random_scenes(seed: int) -> None:
    gt, pr = _random_scene(np.random.default_rng(seed), 60)
    res = argoverse_ap(gt, pr, classes=("Car", "Pedestrian"))
    for cls in ("car", "pedestrian"):
        for t in (0.5, 1.0, 2.0, 4.0):
            want = _av2_reference(gt, pr, cls, t)
            assert res["ap_by_threshold"][cls.capitalize()][f"{t:g}"] == pytest.approx(
                want, abs=1e-9
            )


def test_rotated_iou_matches_shapely() -> None:
    rng = np.random.default_rng(7)
    n = 400
    center = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(-0.5, 0.5, n)]
    size = rng.uniform(0.3, 5.0, (n, 3))
    yaw = rng.uniform(-math.pi, math.pi, n)
    a = Boxes(center, size, yaw, np.zeros((n, 1), np.float32))
    b = Boxes(center[::-1] * 0.5, size[::-1], yaw[::-1], np.zeros((n, 1), np.float32))
    aa = BoxArrays(
        ["Car"] * n,
        center,
        size,
        yaw,
        np.zeros(n, np.int64),
        np.ones(n),
        np.zeros(n, np.int64),
        np.zeros(n),
        -np.ones((n, 4)),
    )
    bb = BoxArrays(
        ["Car"] * n,
        b.center,
        b.size,
        b.yaw,
        np.zeros(n, np.int64),
        np.ones(n),
        np.zeros(n, np.int64),
        np.zeros(n),
        -np.ones((n, 4)),
    )
    for kind in ("bev", "3d"):
        got = paired_iou(a, b, kind)  # type: ignore[arg-type]
        want = np.array([_shapely_iou(aa, i, bb, i, kind) for i in range(n)])
        assert (want > 0.05).sum() > n / 4  # the boxes really overlap
        np.testing.assert_allclose(got, want, atol=1e-9)
