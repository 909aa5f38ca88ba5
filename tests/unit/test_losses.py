"""Student loss: weighted CE + weighted Lovász-softmax against slow references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.errors import DataError
from models.losses import lovasz_softmax, student_loss, weighted_cross_entropy
from models.metrics import confusion_matrix, iou


# ---------------------------------------------------------------------------- references
def ref_lovasz(probs, labels, weights, ignore=0) -> float:
    """Per class: sort (weighted) errors, Jaccard-difference gradient, loop form."""
    N, K = len(probs), len(probs[0])
    keep = [i for i in range(N) if labels[i] != ignore]
    losses = []
    for k in range(K):
        fg = [1.0 if labels[i] == k else 0.0 for i in keep]
        if sum(fg) == 0:
            continue
        errs = [abs(fg[j] - probs[i][k]) * weights[i] for j, i in enumerate(keep)]
        order = sorted(range(len(keep)), key=lambda j: -errs[j])
        gts = sum(fg)
        inter_c, union_c, prev, total = 0.0, 0.0, 0.0, 0.0
        for j in order:
            inter_c += fg[j]
            union_c += 1 - fg[j]
            jac = 1 - (gts - inter_c) / (gts + union_c)
            total += errs[j] * (jac - prev)
            prev = jac
        losses.append(total)
    return sum(losses) / len(losses) if losses else 0.0


def ref_ce(logits, labels, weights, ignore=0) -> float:
    total, m = 0.0, 0
    for i, row in enumerate(logits):
        if labels[i] == ignore:
            continue
        lse = math.log(sum(math.exp(v) for v in row))
        total += weights[i] * (lse - row[labels[i]])
        m += 1
    return total / m if m else 0.0


@st.composite
def batches(draw):
    N = draw(st.integers(1, 25))
    K = draw(st.integers(2, 6))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(N, K, generator=g, dtype=torch.float64) * 2
    labels = torch.randint(0, K, (N,), generator=g)
    weights = torch.rand(N, generator=g, dtype=torch.float64)
    return logits, labels, weights


@settings(max_examples=100, deadline=None)
@given(batch=batches())
def test_lovasz_matches_reference(batch):
    logits, labels, weights = batch
    probs = torch.softmax(logits, dim=1)
    got = lovasz_softmax(probs, labels, weights).item()
    want = ref_lovasz(probs.tolist(), labels.tolist(), weights.tolist())
    assert got == pytest.approx(want, abs=1e-9)
    got1 = lovasz_softmax(probs, labels).item()
    want1 = ref_lovasz(probs.tolist(), labels.tolist(), [1.0] * len(labels))
    assert got1 == pytest.approx(want1, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(batch=batches(), lw=st.sampled_from([0.0, 0.5, 1.0]))
def test_student_loss_matches_reference(batch, lw):
    logits, labels, weights = batch
    got = student_loss(logits, labels, weights, lovasz_weight=lw).item()
    probs = torch.softmax(logits, dim=1).tolist()
    want = ref_ce(logits.tolist(), labels.tolist(), weights.tolist()) + lw * ref_lovasz(
        probs, labels.tolist(), weights.tolist()
    )
    assert got == pytest.approx(want, abs=1e-9)


def test_hard_predictions_give_one_minus_iou():
    # for 0/1 probabilities the Lovász extension equals the discrete Jaccard loss
    rng = np.random.default_rng(0)
    gt = rng.integers(1, 5, 200)
    pred = np.where(rng.random(200) < 0.7, gt, rng.integers(1, 5, 200))
    probs = torch.nn.functional.one_hot(torch.from_numpy(pred), 5).double()
    loss = lovasz_softmax(probs, torch.from_numpy(gt)).item()
    res = iou(confusion_matrix(pred, gt, 5))
    assert loss == pytest.approx(1 - res.miou, abs=1e-9)


def test_perfect_prediction_has_zero_lovasz():
    labels = torch.tensor([1, 2, 2, 3])
    probs = torch.nn.functional.one_hot(labels, 4).float()
    assert lovasz_softmax(probs, labels).item() == pytest.approx(0.0)


def test_uniform_confidence_scales_both_terms():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(50, 5, generator=g)
    labels = torch.randint(1, 5, (50,), generator=g)
    full = student_loss(logits, labels)
    half = student_loss(logits, labels, torch.full((50,), 0.5))
    assert half.item() == pytest.approx(0.5 * full.item(), rel=1e-5)
    assert student_loss(logits, labels, torch.zeros(50)).item() == 0.0


def test_ignored_points_do_not_change_the_loss_or_its_normalisation():
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(30, 4, generator=g)
    labels = torch.randint(1, 4, (30,), generator=g)
    weights = torch.rand(30, generator=g)
    base = student_loss(logits, labels, weights)
    # append 20 ignored points with arbitrary logits: same value (mean over non-ignored)
    extra = torch.randn(20, 4, generator=g) * 10
    logits2 = torch.cat([logits, extra]).requires_grad_()
    labels2 = torch.cat([labels, torch.zeros(20, dtype=torch.long)])
    weights2 = torch.cat([weights, torch.ones(20)])
    loss2 = student_loss(logits2, labels2, weights2)
    assert loss2.item() == pytest.approx(base.item(), rel=1e-6)
    loss2.backward()
    assert logits2.grad is not None
    assert torch.all(logits2.grad[30:] == 0)
    assert torch.any(logits2.grad[:30] != 0)


def test_ce_is_mean_over_non_ignored_points_not_all_points():
    logits = torch.zeros(4, 2)  # CE = log 2 per point
    labels = torch.tensor([1, 1, 0, 0])
    assert weighted_cross_entropy(logits, labels).item() == pytest.approx(math.log(2))


def test_all_ignored_is_zero_with_grad():
    logits = torch.randn(10, 3, requires_grad=True)
    loss = student_loss(logits, torch.zeros(10, dtype=torch.long), torch.rand(10))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert logits.grad is not None and torch.all(logits.grad == 0)


def test_custom_ignore_index_and_bf16_logits():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(20, 4, generator=g)
    labels = torch.randint(0, 4, (20,), generator=g)
    labels[:5] = 3
    a = student_loss(logits, labels, ignore_index=3)
    want = ref_ce(logits.tolist(), labels.tolist(), [1.0] * 20, ignore=3) + ref_lovasz(
        torch.softmax(logits, 1).tolist(), labels.tolist(), [1.0] * 20, ignore=3
    )
    assert a.item() == pytest.approx(want, rel=1e-5)
    b = student_loss(logits.bfloat16(), labels, ignore_index=3)
    assert b.dtype == torch.float32 and b.item() == pytest.approx(a.item(), rel=0.05)


def test_gradcheck():
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(12, 4, generator=g, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 4, (12,), generator=g)
    weights = torch.rand(12, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: student_loss(x, labels, weights), (logits,))


def test_training_steps_reduce_the_loss():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(200, 3, generator=g)
    labels = (x[:, 0] > 0).long() + 1  # classes 1, 2; 0 is ignore
    labels[:20] = 0
    w = torch.nn.Linear(3, 3)
    opt = torch.optim.Adam(w.parameters(), lr=0.05)
    first = None
    for _ in range(60):
        loss = student_loss(w(x), labels, torch.full((200,), 0.8))
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


@pytest.mark.parametrize(
    ("logits", "labels", "weights", "field"),
    [
        (torch.zeros(4), torch.zeros(4, dtype=torch.long), None, "logits"),
        (torch.zeros(4, 3), torch.zeros(5, dtype=torch.long), None, "labels"),
        (torch.zeros(4, 3), torch.full((4,), 3), None, "labels"),
        (torch.zeros(4, 3), torch.full((4,), -1), None, "labels"),
        (torch.zeros(4, 3), torch.zeros(4), None, "labels"),
        (torch.zeros(4, 3), torch.zeros(4, dtype=torch.long), torch.ones(3), "weights"),
        (torch.zeros(4, 3), torch.zeros(4, dtype=torch.long), torch.full((4,), 1.5), "weights"),
        (torch.zeros(4, 3), torch.zeros(4, dtype=torch.long), torch.full((4,), -0.1), "weights"),
        (
            torch.zeros(4, 3),
            torch.zeros(4, dtype=torch.long),
            torch.full((4,), math.nan),
            "weights",
        ),
    ],
)
def test_bad_input_names_the_field(logits, labels, weights, field):
    with pytest.raises(DataError, match=f"^{field}: "):
        student_loss(logits, labels, weights)


def test_class_weights_scale_each_points_cross_entropy_by_its_class():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(40, 4, generator=g)
    labels = torch.randint(0, 4, (40,), generator=g)  # some ignored (0)
    c = torch.rand(40, generator=g)
    w = torch.tensor([0.0, 2.0, 0.5, 1.0])
    ce = torch.nn.functional.cross_entropy(logits, labels, reduction="none")
    keep = labels != 0
    want = (ce * c * w[labels])[keep].sum() / keep.sum()
    got = weighted_cross_entropy(logits, labels, c, class_weights=w)
    assert got.item() == pytest.approx(want.item(), rel=1e-5)
    ones = student_loss(logits, labels, c, class_weights=torch.ones(4))
    assert ones.item() == pytest.approx(student_loss(logits, labels, c).item(), rel=1e-6)
    for bad, why in ((torch.ones(3), r"expected \(4,\)"), (-w, "non-negative")):
        with pytest.raises(DataError, match=why):
            student_loss(logits, labels, class_weights=bad)


def test_soft_targets_equal_hard_ones_when_one_hot_and_mix_classes_otherwise():
    g = torch.Generator().manual_seed(5)
    logits = torch.randn(30, 4, generator=g, requires_grad=True)
    labels = torch.randint(0, 4, (30,), generator=g)  # some ignored (0)
    c = torch.rand(30, generator=g)
    w = torch.tensor([0.0, 2.0, 0.5, 1.0])
    one_hot = torch.nn.functional.one_hot(labels, 4).float()
    for cw in (None, w):
        hard = student_loss(logits, labels, c, class_weights=cw)
        soft = student_loss(logits, labels, c, class_weights=cw, soft=one_hot)
        assert soft.item() == pytest.approx(hard.item(), rel=1e-6)
    # a point's soft CE is the q-weighted mix of its per-class CEs, ignored points excluded
    q = torch.softmax(torch.randn(30, 4, generator=g), dim=1)
    logp = torch.log_softmax(logits, dim=1)
    keep = labels != 0
    want = (-(q * logp).sum(1) * c)[keep].sum() / keep.sum()
    got = weighted_cross_entropy(logits, labels, c, soft=q)
    assert got.item() == pytest.approx(want.item(), rel=1e-6)
    got.backward()
    assert logits.grad is not None and bool(logits.grad[~keep].eq(0).all())
    with pytest.raises(DataError, match=r"^soft: expected \(30, 4\)"):
        student_loss(logits, labels, c, soft=q[:, :3])
