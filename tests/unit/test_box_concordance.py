"""Rotated box IoU and per-box concordance (greedy clustering + the concordance rule)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from models.box_concordance import Boxes, box_concordance, box_iou
from models.errors import DataError


def boxes(rows, probs) -> Boxes:
    """rows: (x, y, z, l, w, h, yaw) per box."""
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    pr = np.asarray(probs, dtype=np.float64)
    return Boxes.from_arrays(arr[:, :3], arr[:, 3:6], arr[:, 6], pr)


def one(x=0.0, y=0.0, z=0.0, ln=4.0, w=2.0, h=1.5, yaw=0.0, k=3) -> Boxes:
    return boxes([[x, y, z, ln, w, h, yaw]], np.full((1, k), 1 / k))


def pick(b: Boxes, i: int) -> Boxes:
    return Boxes(b.center[[i]], b.size[[i]], b.yaw[[i]], b.probs[[i]])


# ---------------------------------------------------------------------------- IoU
def sampled_iou(a: Boxes, b: Boxes, n: int = 600) -> float:
    """Grid-sampling estimate of the BEV IoU (slow reference)."""
    ca, cb = a.corners_bev()[0], b.corners_bev()[0]
    pts = np.concatenate([ca, cb])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)

    def inside(box: Boxes) -> np.ndarray:
        d = grid - box.center[0, :2]
        c, s = math.cos(box.yaw[0]), math.sin(box.yaw[0])
        u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        return (np.abs(u) <= box.size[0, 0] / 2) & (np.abs(v) <= box.size[0, 1] / 2)

    ia, ib = inside(a), inside(b)
    return float((ia & ib).sum() / max((ia | ib).sum(), 1))


def test_iou_known_values():
    a = one(ln=2, w=2)
    assert box_iou(a, a)[0] == pytest.approx(1.0)
    assert box_iou(a, one(x=1, ln=2, w=2))[0] == pytest.approx(1 / 3)
    assert box_iou(a, one(x=5, ln=2, w=2))[0] == 0.0
    # a square and itself turned by 45 degrees: intersection is a regular octagon
    assert box_iou(one(ln=1, w=1), one(ln=1, w=1, yaw=math.pi / 4))[0] == pytest.approx(
        math.sqrt(2) / 2, abs=1e-9
    )
    # heading and heading + pi describe the same box
    assert box_iou(one(yaw=0.3), one(yaw=0.3 + math.pi))[0] == pytest.approx(1.0)
    # a box inside another
    assert box_iou(one(ln=4, w=4), one(ln=2, w=2, yaw=0.7))[0] == pytest.approx(4 / 16)


def test_iou_3d_uses_vertical_overlap():
    a = one(z=0.0, h=2.0)
    assert box_iou(a, one(z=1.0, h=2.0), "3d")[0] == pytest.approx(1 / 3)
    assert box_iou(a, one(z=3.0, h=2.0), "3d")[0] == 0.0
    assert box_iou(a, one(z=3.0, h=2.0), "bev")[0] == pytest.approx(1.0)
    with pytest.raises(DataError, match="iou_kind"):
        box_iou(a, a, "2d")  # type: ignore[arg-type]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
    st.lists(st.floats(0.5, 5), min_size=4, max_size=4),
    st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2),
)
# two unit squares a float32 epsilon of yaw apart (an IoU of 1 + 6e-8 before the bound)
@example([0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.0, 5.960464477539063e-08])
def test_iou_matches_sampling_and_is_symmetric(offset, dims, yaws):
    a = one(ln=dims[0], w=dims[1], yaw=yaws[0])
    b = one(x=offset[0], y=offset[1], ln=dims[2], w=dims[3], yaw=yaws[1])
    got = box_iou(a, b)[0]
    assert got == pytest.approx(box_iou(b, a)[0], abs=1e-9)
    assert 0.0 <= got <= 1.0 + 1e-12
    assert got == pytest.approx(sampled_iou(a, b), abs=0.02)


def test_iou_one_against_many_vectorised():
    rows = [[0, 0, 0, 2, 2, 1, 0], [1, 0, 0, 2, 2, 1, 0], [9, 9, 0, 2, 2, 1, 0]]
    many = boxes(rows, np.ones((3, 1)))
    np.testing.assert_allclose(box_iou(one(ln=2, w=2, h=1, k=1), many), [1, 1 / 3, 0])
    assert box_iou(one(), boxes(np.zeros((0, 7)), np.zeros((0, 3)))).shape == (0,)
    with pytest.raises(DataError, match="exactly one"):
        box_iou(many, many)


# ---------------------------------------------------------------------------- concordance
def test_worked_example():
    car, ped = 1, 2
    t0 = boxes(
        [[0, 0, 0, 4, 2, 1.5, 0.0], [20, 0, 0, 1, 1, 1.8, 0]], [[0, 0.7, 0.3], [0, 0.4, 0.6]]
    )
    t1 = boxes([[0.2, 0, 0, 4, 2, 1.5, 0.05]], [[0, 0.9, 0.1]])  # strongest car box
    t2 = boxes(
        [[0.1, 0.1, 0, 4.2, 2, 1.5, 0.0], [20.1, 0, 0, 1, 1, 1.8, 0]],
        [[0, 0.2, 0.8], [0, 0.45, 0.55]],
    )
    res = box_concordance([t0, t1, t2], lam=0.1)
    assert len(res) == 2
    # cluster 0: seeded by teacher 1's 0.9 car; teacher 0 agrees (car), teacher 2 says ped
    assert res.label[0] == car and res.strongest[0] == 1 and res.source[0] == 0
    assert res.votes[0] == 2 and int(res.agreement[0]) == 0b011
    assert res.confidence[0] == pytest.approx(1.0)  # 0.9 + 0.1 clipped... 1.0
    np.testing.assert_allclose(res.center[0], [0.2, 0, 0])  # geometry of the strongest box
    assert res.yaw[0] == pytest.approx(0.05)
    np.testing.assert_array_equal(res.members[0], [0, 0, 0])
    # cluster 1: teacher 0's 0.6 ped and teacher 2's 0.55 ped; teacher 1 has no box there
    assert res.label[1] == ped and res.strongest[1] == 0
    assert res.votes[1] == 2 and res.confidence[1] == pytest.approx(0.7)
    np.testing.assert_array_equal(res.members[1], [1, -1, 1])
    assert res.kept.all()
    kept = box_concordance([t0, t1, t2], lam=0.1, theta=0.8)
    np.testing.assert_array_equal(kept.kept, [True, False])
    assert len(kept.selected()) == 1 and kept.selected().label[0] == car
    per_class = box_concordance([t0, t1, t2], lam=0.1, theta=np.array([0, 1.01, 0.5], np.float32))
    np.testing.assert_array_equal(per_class.kept, [False, True])


def test_teacher_with_two_boxes_in_a_cluster_counts_once():
    t0 = boxes([[0, 0, 0, 4, 2, 1, 0], [0.1, 0, 0, 4, 2, 1, 0]], [[0.2, 0.8], [0.4, 0.6]])
    t1 = boxes([[0, 0.1, 0, 4, 2, 1, 0]], [[0.1, 0.9]])
    res = box_concordance([t0, t1], lam=0.1)
    assert len(res) == 1 and res.votes[0] == 2
    assert res.confidence[0] == pytest.approx(1.0)
    np.testing.assert_array_equal(res.members[0], [0, 0])  # teacher 0's stronger box


def test_single_teacher_lambda_zero_and_empty():
    t0 = boxes([[0, 0, 0, 4, 2, 1, 0], [10, 0, 0, 4, 2, 1, 0]], [[0.3, 0.7], [0.6, 0.4]])
    res = box_concordance([t0], lam=0.0)
    np.testing.assert_array_equal(res.label, [1, 0])
    np.testing.assert_allclose(res.confidence, [0.7, 0.6])
    np.testing.assert_array_equal(res.votes, [1, 1])
    empty = boxes(np.zeros((0, 7)), np.zeros((0, 2)))
    assert len(box_concordance([empty, empty])) == 0
    mixed = box_concordance([empty, t0], theta=0.65)
    np.testing.assert_array_equal(mixed.strongest, [1, 1])
    np.testing.assert_array_equal(mixed.kept, [True, False])


def test_ties_lowest_teacher_then_lowest_class():
    t0 = boxes([[0, 0, 0, 4, 2, 1, 0]], [[0.5, 0.5]])
    t1 = boxes([[0, 0, 0, 4, 2, 1, 0]], [[0.5, 0.5]])
    res = box_concordance([t0, t1])
    assert res.strongest[0] == 0 and res.label[0] == 0 and res.votes[0] == 2


# slow reference straight from METHOD.md, using box_iou only for geometry
def reference(teachers, lam, thr):
    pool = [(t, i) for t, b in enumerate(teachers) for i in range(len(b))]
    strength = {(t, i): float(teachers[t].probs[i].max()) for t, i in pool}
    remaining = sorted(pool, key=lambda ti: (-strength[ti], ti[0], ti[1]))
    out = []
    while remaining:
        seed = remaining[0]
        sb = teachers[seed[0]]
        seed_box = pick(sb, seed[1])
        cluster = []
        for ti in remaining:
            if ti == seed or box_iou(seed_box, pick(teachers[ti[0]], ti[1]))[0] > thr:
                cluster.append(ti)
        remaining = [ti for ti in remaining if ti not in cluster]
        k_star = int(np.argmax(sb.probs[seed[1]]))
        voters = set()
        for t in range(len(teachers)):
            mine = [ti for ti in cluster if ti[0] == t]  # already strongest-first
            if mine and int(np.argmax(teachers[t].probs[mine[0][1]])) == k_star:
                voters.add(t)
        c = min(1.0, strength[seed] + lam * (len(voters) - 1))
        out.append((seed, k_star, c, len(voters)))
    return out


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.lists(
            st.tuples(
                st.integers(0, 3),
                st.integers(0, 1),
                st.floats(-0.4, 0.4),
                st.floats(-0.3, 0.3),
                st.integers(1, 5),
                st.integers(1, 5),
            ),
            max_size=5,
        ),
        min_size=1,
        max_size=4,
    ),
    st.sampled_from([0.0, 0.1, 0.3]),
    st.sampled_from([0.1, 0.3, 0.5]),
)
def test_matches_reference(spec, lam, thr):
    teachers = []
    for rows in spec:
        geo = [[4.0 * gx + dx, 3.0 * gy, 0, 4, 2, 1.5, yaw] for gx, gy, dx, yaw, _, _ in rows]
        pr = np.array([[a, b, 1.0] for *_, a, b in rows], dtype=np.float64).reshape(-1, 3)
        pr = pr / pr.sum(axis=1, keepdims=True) if len(pr) else pr
        teachers.append(boxes(np.array(geo).reshape(-1, 7), pr))
    res = box_concordance(teachers, lam=lam, iou_threshold=thr)
    ref = reference(teachers, lam, thr)
    assert len(res) == len(ref)
    for m, (seed, k_star, c, votes) in enumerate(ref):
        assert (res.strongest[m], res.source[m]) == seed
        assert res.label[m] == k_star and res.votes[m] == votes
        assert res.confidence[m] == pytest.approx(c, abs=1e-6)


def test_bad_input():
    good = one()
    with pytest.raises(DataError, match="teachers"):
        box_concordance([])
    with pytest.raises(DataError, match="number of classes"):
        box_concordance([one(k=3), one(k=4)])
    with pytest.raises(DataError, match="lambda"):
        box_concordance([good], lam=-1)
    with pytest.raises(DataError, match="iou_threshold"):
        box_concordance([good], iou_threshold=1.0)
    with pytest.raises(DataError, match="theta"):
        box_concordance([good], theta=np.zeros(2, np.float32))
    with pytest.raises(DataError, match=r"boxes\.size: box sizes must be > 0"):
        boxes([[0, 0, 0, 0, 2, 1, 0]], [[1.0]])
    with pytest.raises(DataError, match=r"boxes\.center"):
        Boxes.from_arrays(np.zeros((2, 2)), np.ones((2, 3)), np.zeros(2), np.ones((2, 1)))
    with pytest.raises(DataError, match=r"boxes\.probs"):
        Boxes.from_arrays(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(2), np.ones((3, 1)))
    with pytest.raises(DataError, match=r"boxes\.yaw: contains NaN"):
        Boxes.from_arrays(np.zeros((1, 3)), np.ones((1, 3)), [math.nan], np.ones((1, 1)))
    with pytest.raises(DataError, match=r"boxes\.probs: probabilities"):
        Boxes.from_arrays(np.zeros((1, 3)), np.ones((1, 3)), [0.0], [[2.0]])
    with pytest.raises(DataError, match="yaw 1"):
        Boxes.from_arrays(np.zeros((2, 3)), np.ones((2, 3)), [0.0], np.ones((2, 1)))


def test_member_spread_covers_the_voting_members_only() -> None:
    from models.box_concordance import member_spread

    def b(x: float, yaw: float, cls: int) -> Boxes:
        p = np.zeros((1, 3), np.float32)
        p[0, cls] = 0.9 - 0.1 * x  # the first teacher's box is the strongest
        return Boxes.from_arrays([[x, 0, 0]], [[4, 2, 1.5]], [yaw], p)

    teachers = [
        b(0.0, 0.1, 1),
        b(0.4, 0.1 + math.pi - 0.05, 1),
        b(0.8, 0.1, 2),
        Boxes.from_arrays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3))),
    ]
    pl = box_concordance(teachers, lam=0.1, iou_threshold=0.3)
    assert len(pl) == 1 and pl.votes[0] == 2  # teachers 0 and 1 vote class 1, teacher 2 not
    dist, turn = member_spread(teachers, pl)
    assert dist[0] == pytest.approx(0.4)  # the class-2 box at 0.8 m does not count
    assert turn[0] == pytest.approx(0.05)  # a reversed heading is 0.05 rad off, not pi - 0.05
