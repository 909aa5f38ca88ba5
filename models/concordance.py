"""Per-point concordance of temporal teachers, and the two baselines (CT, ensemble).

For every point and teacher ``t`` with softmax output ``y^t`` (over all K training ids):

1. ``k_t = argmax_k y^t_k``                       (each teacher's label)
2. ``T* = argmax_t max_k y^t_k``, ``k* = k_{T*}``, ``y* = y^{T*}_{k*}``
3. ``c = min(1, y* + lam * #{t != T*: k_t == k*})``
4. optionally ``label = ignore_id`` where ``c < theta`` (global, or per class indexed by k*).

Tie rule (same as ``np.argmax``): the lowest class index wins among equal probabilities and
the lowest teacher index wins among equal maxima. NaN or values outside ``[0, 1]`` are
rejected with :class:`DataError`.

Speed: the hot path is compiled with numba, one pass over ``(T, P, K)`` that reduces every
teacher row to one integer key (value bits above the class index), because every NumPy
formulation needs reductions along the short innermost K axis: ``argmax(axis=2)`` alone
costs ~10x a contiguous ``probs.max(axis=0)`` and the NumPy backend as a whole ~20x. For
2-4 teachers a block kernel reduces the teachers' rows side by side and derives the outputs
without branches; other T take the general kernel. ``threads`` splits the points over
threads (the kernels release the GIL). Measured in bench/concordance_speed.py. The NumPy
formulation is kept as ``backend="numpy"`` (and as the fallback when numba is missing or
the input needs the exact float path); all give bit-identical results (tested).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.errors import DataError

IGNORE_ID = 0
MAX_TEACHERS = 64  # the agreement bitmask is a uint64
# Below this many probabilities NumPy is fast enough and "auto" skips numba's one-off
# import/JIT-cache load (~0.5-2 s per process).
AUTO_NUMBA_MIN_SIZE = 1 << 18
_RANGE_TOL = 1e-3  # softmax outputs may overshoot 1 by rounding

Backend = Literal["auto", "numba", "numpy"]
Theta = float | NDArray[np.float32] | None


@dataclass(frozen=True)
class PseudoLabels:
    """Per-point pseudo-labels of one scan; every array has shape ``(P,)``.

    ``label`` int64 k* (``ignore_id`` where thresholded out); ``confidence`` float32 c in
    [0, 1]; ``votes`` uint8 number of teachers whose argmax is k* (1..T, T* included);
    ``agreement`` uint64 bitmask, bit t set iff teacher t voted k*; ``entropy`` float32
    entropy (nats) of the teachers' votes over classes; ``strongest`` int16 index of T*.
    """

    label: NDArray[np.int64]
    confidence: NDArray[np.float32]
    votes: NDArray[np.uint8]
    agreement: NDArray[np.uint64]
    entropy: NDArray[np.float32]
    strongest: NDArray[np.int16]

    @property
    def num_points(self) -> int:
        return int(self.label.shape[0])

    def kept(self, ignore_id: int = IGNORE_ID) -> NDArray[np.bool_]:
        """``(P,) bool``: points whose label is not the ignore id."""
        return np.asarray(self.label != ignore_id)


# ---------------------------------------------------------------------------- validation
def _as_probs(probs: NDArray[Any], ndim: int, what: str) -> NDArray[np.float32]:
    arr = np.asarray(probs)
    if arr.ndim != ndim:
        shape = "(T, P, K)" if ndim == 3 else "(P, K)"
        raise DataError(what, f"expected a {ndim}-D {shape} array, got shape {arr.shape}")
    if arr.shape[-1] < 1:
        raise DataError(what, "needs at least one class (K >= 1)")
    if not np.issubdtype(arr.dtype, np.floating):
        raise DataError(what, f"expected float probabilities, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _check_range(lo: NDArray[np.float32], hi: NDArray[np.float32], what: str) -> None:
    """``lo``/``hi``: per-(teacher, point) min/max over K (NaN propagates into them)."""
    if lo.size == 0:
        return
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise DataError(what, "contains NaN or infinite probabilities")
    if lo.min() < -_RANGE_TOL or hi.max() > 1 + _RANGE_TOL:
        raise DataError(what, f"probabilities must lie in [0, 1], got [{lo.min()}, {hi.max()}]")


def check_lambda(lam: float) -> float:
    """``lam`` as float; :class:`DataError` unless finite and >= 0."""
    if not (math.isfinite(lam) and lam >= 0):
        raise DataError("lambda", f"must be a finite number >= 0, got {lam}")
    return float(lam)


# ---------------------------------------------------------------------------- vote statistics
def _vote_entropy(choice: NDArray[np.int64]) -> NDArray[np.float32]:
    """Entropy (nats) of the class histogram of ``choice: (T, P)`` teacher votes -> ``(P,)``.

    Uses ``H = -(1/T) sum_t log(n_t / T)`` with ``n_t`` the number of teachers voting like t,
    which equals ``-sum_k p_k log p_k`` without a ``(P, K)`` histogram.
    """
    T = choice.shape[0]
    same = np.zeros(choice.shape, dtype=np.float64)
    for t in range(T):  # loops over teachers only
        same += choice == choice[t]
    ent = -np.log(same / T).sum(axis=0) / T
    out: NDArray[np.float32] = np.maximum(ent, 0.0).astype(np.float32)  # -0.0 -> 0.0
    return out


def vote_stats(
    choice: NDArray[np.int64], label: NDArray[np.int64]
) -> tuple[NDArray[np.uint8], NDArray[np.uint64]]:
    """Votes ``(P,) uint8`` and agreement bitmask ``(P,) uint64`` of ``choice: (T, P)``
    teacher labels (-1 = no vote) for ``label: (P,)``."""
    agree = choice == label[None, :]
    votes = agree.sum(axis=0).astype(np.uint8)
    bits = np.left_shift(np.uint64(1), np.arange(choice.shape[0], dtype=np.uint64))
    mask = np.bitwise_or.reduce(np.where(agree, bits[:, None], np.uint64(0)), axis=0)
    return votes, np.asarray(mask, dtype=np.uint64)


def agreement_confidence(
    y_star: NDArray[np.float32], votes: NDArray[np.uint8], lam: float
) -> NDArray[np.float32]:
    """``c = min(1, y* + lam * (votes - 1))`` in float32; ``votes`` counts T* itself."""
    y = np.asarray(y_star, dtype=np.float32)
    c = np.minimum(np.float32(1), y + np.float32(lam) * (votes.astype(np.float32) - 1))
    return c.astype(np.float32)


# ---------------------------------------------------------------------------- numpy backend
def _concordance_numpy(probs: NDArray[np.float32], lam: float) -> PseudoLabels:
    P = probs.shape[1]
    choice = probs.argmax(axis=2)  # (T, P) k_t, lowest class wins ties
    top = np.take_along_axis(probs, choice[..., None], axis=2)[..., 0]  # (T, P) max_k y^t
    _check_range(probs.min(axis=2), top, "probs")
    strongest = top.argmax(axis=0)  # (P,) T*, lowest teacher wins ties
    cols = np.arange(P)
    label = choice[strongest, cols].astype(np.int64)
    y_star = top[strongest, cols]
    votes, agreement = vote_stats(choice, label)
    return PseudoLabels(
        label=label,
        confidence=agreement_confidence(y_star, votes, lam),
        votes=votes,
        agreement=agreement,
        entropy=_vote_entropy(choice),
        strongest=strongest.astype(np.int16),
    )


# ---------------------------------------------------------------------------- numba backend
def _kernel_py(
    probs: NDArray[np.float32],
    bits: NDArray[np.int32],
    lam: float,
    start: int,
    stop: int,
    label: NDArray[np.int64],
    conf: NDArray[np.float32],
    votes: NDArray[np.uint8],
    agreement: NDArray[np.uint64],
    entropy: NDArray[np.float32],
    strongest: NDArray[np.int16],
) -> int:
    """Fused single pass over points ``start:stop`` of ``probs: (T, P, K)``, any T <= 64;
    ``bits`` is its int32 view.

    For non-negative floats the int32 bit pattern orders like the value, so
    ``(bits << 8) | (255 - k)`` is an integer key whose maximum gives the row's max and
    its lowest index at once, a branch-free reduction the compiler vectorises (K <= 256).
    Returns the number of suspicious rows (negative, > 1, NaN, inf): the caller then
    re-validates and recomputes on the exact float path.
    """
    T, K = probs.shape[0], probs.shape[2]
    choice = np.empty(T, dtype=np.int64)
    neg_log = np.zeros(T + 1, dtype=np.float64)  # -log(n/T)/T for n teachers voting alike
    for n in range(1, T + 1):
        neg_log[n] = -math.log(n / T) / T
    one_bits = np.int64(0x3F800000)  # bit pattern of 1.0f
    lam32 = np.float32(lam)
    bad = 0
    for p in range(start, stop):
        best_bits = np.int64(-1)
        best_t = 0
        for t in range(T):
            key = np.int64(-(1 << 62))
            low = np.int32(0)
            for k in range(K):
                b = bits[t, p, k]
                key = max(key, (np.int64(b) << 8) | (255 - k))
                low = min(low, b)
            choice[t] = 255 - (key & 255)
            vb = key >> 8
            if low < 0 or vb > one_bits:
                bad += 1
            if vb > best_bits:  # strict: the lowest teacher wins ties
                best_bits = vb
                best_t = t
        ks = choice[best_t]
        n_agree = 0
        mask = np.uint64(0)
        h = 0.0
        for t in range(T):
            kt = choice[t]
            if kt == ks:
                n_agree += 1
                mask |= np.uint64(1) << np.uint64(t)
            same = 0
            for s in range(T):
                same += choice[s] == kt
            h += neg_log[same]
        c = probs[best_t, p, ks] + lam32 * np.float32(n_agree - 1)
        label[p] = ks
        conf[p] = c if c < np.float32(1.0) else np.float32(1.0)
        votes[p] = n_agree
        agreement[p] = mask
        entropy[p] = h if h > 0.0 else 0.0
        strongest[p] = best_t
    return bad


_BLOCK = 256  # points per block of the 2-4 teacher kernel; its scratch (13 KiB) stays in L1


def _kernel4_py(
    probs: NDArray[np.float32],
    bits: NDArray[np.int32],
    lam: float,
    start: int,
    stop: int,
    label: NDArray[np.int64],
    conf: NDArray[np.float32],
    votes: NDArray[np.uint8],
    agreement: NDArray[np.uint64],
    entropy: NDArray[np.float32],
    strongest: NDArray[np.int16],
) -> int:
    """The same rule and outputs as :func:`_kernel_py` for ``2 <= T <= 4`` teachers, faster.

    Why a second kernel: the general one reduces one teacher row at a time and then
    decides per point with data-dependent branches, so it runs at about 2.5x a
    ``probs.max(axis=0)`` pass. Here, per block of points, (1) one loop over K reduces all
    teachers' rows side by side into their integer keys (independent chains the compiler
    vectorises), and (2) a second loop over the block's points derives the outputs from the
    keys with arithmetic only (no branches, no lookups), so it vectorises across points;
    the vote entropy, which depends only on which teachers agree, is then looked up from a
    64-entry table in a loop of its own. Teachers are padded to 4 with copies of the last
    one, which never win the vote (the lowest teacher wins ties) and are masked out of votes
    and entropy. The table adds the same float64 terms in the same order as the general
    kernel, so the results are bit-identical. Returns 1 when some value is negative, > 1,
    NaN or inf.
    """
    T, K = probs.shape[0], probs.shape[2]
    neg_log = np.zeros(T + 1, dtype=np.float64)
    for n in range(1, T + 1):
        neg_log[n] = -math.log(n / T) / T
    # The vote entropy depends only on which teachers agree: a 6-bit pattern of the pairs
    # (0,1) (0,2) (0,3) (1,2) (1,3) (2,3). Each entry adds the general kernel's terms in its
    # order; pairs with a padding teacher (index >= T) are ignored.
    pair_a = (0, 0, 0, 1, 1, 2)
    pair_b = (1, 2, 3, 2, 3, 3)
    ent_table = np.empty(64, dtype=np.float32)
    same = np.empty(4, dtype=np.int64)
    for code in range(64):
        same[:] = 1
        for i in range(6):
            if (code >> i) & 1 and pair_b[i] < T:
                same[pair_a[i]] += 1
                same[pair_b[i]] += 1
        h = 0.0
        for t in range(T):
            h += neg_log[same[t]]
        ent_table[code] = h if h > 0.0 else 0.0
    one_bits = np.int64(0x3F800000)
    lowest = np.int64(-(1 << 62))
    lam32 = np.float32(lam)
    t1, t2, t3 = min(1, T - 1), min(2, T - 1), min(3, T - 1)
    v1, v2, v3 = -np.int64(T > 1), -np.int64(T > 2), -np.int64(T > 3)  # all-ones if present
    keys = np.empty((4, _BLOCK), dtype=np.int64)
    y_bits = np.empty(_BLOCK, dtype=np.int32)
    y_star = y_bits.view(np.float32)
    agree = np.empty(_BLOCK, dtype=np.int64)
    pattern = np.empty(_BLOCK, dtype=np.int64)
    ored = np.int32(0)  # sign bit set iff some value is negative (or -0.0, -NaN)
    top = np.int64(0)  # largest key: above 1.0f iff some value is > 1, +inf or +NaN
    for first in range(start, stop, _BLOCK):
        n = min(_BLOCK, stop - first)
        # (1) row keys, teachers side by side; T = 3 gets a loop without padding
        if T == 3:
            for j in range(n):
                a0 = a1 = a2 = lowest
                p = first + j
                for k in range(K):
                    b0, b1, b2 = bits[0, p, k], bits[1, p, k], bits[2, p, k]
                    a0 = max(a0, (np.int64(b0) << 8) | (255 - k))
                    a1 = max(a1, (np.int64(b1) << 8) | (255 - k))
                    a2 = max(a2, (np.int64(b2) << 8) | (255 - k))
                    ored |= (b0 | b1) | b2
                keys[0, j] = a0
                keys[1, j] = a1
                keys[2, j] = a2
                keys[3, j] = a2
        else:
            for j in range(n):
                a0 = a1 = a2 = a3 = lowest
                p = first + j
                for k in range(K):
                    b0, b1, b2, b3 = bits[0, p, k], bits[t1, p, k], bits[t2, p, k], bits[t3, p, k]
                    a0 = max(a0, (np.int64(b0) << 8) | (255 - k))
                    a1 = max(a1, (np.int64(b1) << 8) | (255 - k))
                    a2 = max(a2, (np.int64(b2) << 8) | (255 - k))
                    a3 = max(a3, (np.int64(b3) << 8) | (255 - k))
                    ored |= (b0 | b1) | (b2 | b3)
                keys[0, j] = a0
                keys[1, j] = a1
                keys[2, j] = a2
                keys[3, j] = a3
        # (2) outputs from the keys, lane-wise over the block's points
        for j in range(n):
            a0, a1, a2, a3 = keys[0, j], keys[1, j], keys[2, j], keys[3, j]
            top = max(top, max(max(a0, a1), max(a2, a3)))
            # the strongest opinion, lowest teacher on ties: value bits above a teacher rank
            s = max(
                max(((a0 >> 8) << 2) | 3, ((a1 >> 8) << 2) | 2),
                max(((a2 >> 8) << 2) | 1, (a3 >> 8) << 2),
            )
            best = 3 - (s & 3)
            y_bits[j] = np.int32(s >> 2)
            k0, k1, k2, k3 = 255 - (a0 & 255), 255 - (a1 & 255), 255 - (a2 & 255), 255 - (a3 & 255)
            ks = k0 * (best == 0) + k1 * (best == 1) + k2 * (best == 2) + k3 * (best == 3)
            e0, e1, e2, e3 = np.int64(k0 == ks), v1 & (k1 == ks), v2 & (k2 == ks), v3 & (k3 == ks)
            pattern[j] = (
                np.int64(k0 == k1)
                | (np.int64(k0 == k2) << 1)
                | (np.int64(k0 == k3) << 2)
                | (np.int64(k1 == k2) << 3)
                | (np.int64(k1 == k3) << 4)
                | (np.int64(k2 == k3) << 5)
            )
            p = first + j
            label[p] = ks
            votes[p] = e0 + e1 + e2 + e3
            agreement[p] = np.uint64(e0 | (e1 << 1) | (e2 << 2) | (e3 << 3))
            strongest[p] = best
            agree[j] = e0 + e1 + e2 + e3 - 1
        # y_star aliases y_bits, so confidence gets its own loop; a table lookup would keep
        # the loop above from vectorising, so entropy gets one too
        for j in range(n):
            c = y_star[j] + lam32 * np.float32(agree[j])
            conf[first + j] = c if c < np.float32(1.0) else np.float32(1.0)
        for j in range(n):
            entropy[first + j] = ent_table[pattern[j]]
    return int(ored < 0 or (top >> 8) > one_bits)


Kernel = Callable[..., int]
_kernels: tuple[Kernel, Kernel] | None = None
_numba_failed = False
# Points per thread below which a second thread costs more than it saves.
MIN_POINTS_PER_THREAD = 1 << 14


def _get_kernels() -> tuple[Kernel, Kernel] | None:
    """(general, T <= 4) kernels, compiled on first use (cached on disk by numba);
    ``None`` without numba."""
    global _kernels, _numba_failed
    if _kernels is None and not _numba_failed:
        try:
            import numba
        except ImportError:  # pragma: no cover - numba is a declared dependency
            _numba_failed = True
            return None
        jit = numba.njit(cache=True, nogil=True, boundscheck=False)
        _kernels = (jit(_kernel_py), jit(_kernel4_py))
    return _kernels


def _run_split(kernel: Kernel, args: tuple[Any, ...], outs: tuple[Any, ...], threads: int) -> int:
    """Run ``kernel`` over the points in ``threads`` contiguous ranges, one per thread.

    The kernels release the GIL and write disjoint ranges of ``outs``; the threads are
    started and joined here, so none outlives the call (safe across ``fork``).
    """
    P = args[0].shape[1]
    n = max(1, min(threads, P // MIN_POINTS_PER_THREAD))
    bounds = [P * i // n for i in range(n + 1)]
    bad = [0] * n

    def work(i: int) -> None:
        bad[i] = kernel(*args, bounds[i], bounds[i + 1], *outs)

    helpers = [threading.Thread(target=work, args=(i,)) for i in range(1, n)]
    for th in helpers:
        th.start()
    try:
        work(0)
    finally:
        for th in helpers:
            th.join()
    return sum(bad)


def _concordance_numba(probs: NDArray[np.float32], lam: float, threads: int) -> PseudoLabels | None:
    """``None`` when numba is missing, K > 256, or the input needs the exact float path."""
    kernels = _get_kernels()
    T, P, K = probs.shape
    if kernels is None or K > 256:
        return None
    label = np.empty(P, dtype=np.int64)
    conf = np.empty(P, dtype=np.float32)
    votes = np.empty(P, dtype=np.uint8)
    agreement = np.empty(P, dtype=np.uint64)
    entropy = np.empty(P, dtype=np.float32)
    strongest = np.empty(P, dtype=np.int16)
    outs = (label, conf, votes, agreement, entropy, strongest)
    kernel = kernels[1] if 2 <= T <= 4 else kernels[0]
    bad = _run_split(kernel, (probs, probs.view(np.int32), lam), outs, threads)
    if bad:
        # raises on real problems; tiny negatives / overshoots within tolerance go the float way
        _check_range(probs.min(axis=2), probs.max(axis=2), "probs")
        return None
    return PseudoLabels(label, conf, votes, agreement, entropy, strongest)


# ---------------------------------------------------------------------------- public API
def concordance(
    probs: NDArray[np.float32],
    lam: float = 0.1,
    theta: Theta = None,
    ignore_id: int = IGNORE_ID,
    backend: Backend = "auto",
    threads: int = 1,
) -> PseudoLabels:
    """Concordance pseudo-labels of ``T >= 1`` teachers.

    ``probs``: ``(T, P, K)`` float32 softmax outputs (any float dtype is cast), T <= 64.
    ``lam``: agreement bonus per agreeing other teacher (>= 0). ``theta``: ``None`` (no
    threshold), a float, or a ``(K,)`` per-class array indexed by k*; points with
    ``c < theta`` get ``ignore_id``. ``backend``: ``"auto"`` (numba for large inputs),
    ``"numba"`` or ``"numpy"``; all give the same result. ``threads``: how many threads the
    numba backend may split the points over (at least 16,384 points each; same result).
    Returns :class:`PseudoLabels`.
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    arr = _as_probs(probs, 3, "probs")
    T = arr.shape[0]
    if not 1 <= T <= MAX_TEACHERS:
        raise DataError("probs", f"needs 1..{MAX_TEACHERS} teachers, got T={T}")
    lam = check_lambda(lam)
    if backend == "numba" and _get_kernels() is None:
        raise RuntimeError("backend='numba' requested but numba is not installed")
    use_numba = backend == "numba" or (backend == "auto" and arr.size >= AUTO_NUMBA_MIN_SIZE)
    pl = _concordance_numba(arr, lam, threads) if use_numba else None
    if pl is None:
        pl = _concordance_numpy(arr, lam)
    return pl if theta is None else apply_threshold(pl, theta, ignore_id, num_classes=arr.shape[2])


def below_threshold(
    confidence: NDArray[np.float32],
    label: NDArray[np.int64],
    theta: float | NDArray[np.float32],
    num_classes: int | None = None,
) -> NDArray[np.bool_]:
    """``(P,) bool``: ``confidence < theta`` (a float, or ``(K,)`` per class indexed by
    ``label``); :class:`DataError` naming ``theta`` when it is malformed."""
    th = np.asarray(theta, dtype=np.float32)
    if th.ndim == 0:
        if not np.isfinite(th):
            raise DataError("theta", f"must be finite, got {float(th)}")
        return np.asarray(confidence < th)
    if th.ndim != 1:
        raise DataError("theta", f"must be a number or a (K,) array, got shape {th.shape}")
    if num_classes is not None and th.shape[0] != num_classes:
        raise DataError(
            "theta", f"per-class theta has {th.shape[0]} entries, expected K={num_classes}"
        )
    if label.size and int(label.max()) >= th.shape[0]:
        top = int(label.max())
        raise DataError("theta", f"per-class theta: {th.shape[0]} entries, label {top} occurs")
    if not np.isfinite(th).all():
        raise DataError("theta", "per-class thresholds must be finite")
    return np.asarray(confidence < th[label])


def apply_threshold(
    pl: PseudoLabels,
    theta: float | NDArray[np.float32],
    ignore_id: int = IGNORE_ID,
    num_classes: int | None = None,
) -> PseudoLabels:
    """Set ``label = ignore_id`` where ``confidence < theta``; other fields are unchanged.

    ``theta``: a float, or a ``(K,)`` float array of per-class thresholds indexed by the
    point's label (``num_classes``, when given, is checked against K).
    """
    below = below_threshold(pl.confidence, pl.label, theta, num_classes)
    return replace(pl, label=np.where(below, np.int64(ignore_id), pl.label).astype(np.int64))


def confidence_threshold(
    probs: NDArray[np.float32], theta: Theta = None, ignore_id: int = IGNORE_ID
) -> PseudoLabels:
    """CT baseline: one teacher's ``(P, K)`` probabilities; label = argmax, c = max prob."""
    arr = _as_probs(probs, 2, "probs")
    return concordance(arr[None], lam=0.0, theta=theta, ignore_id=ignore_id)


def ensemble(
    probs: NDArray[np.float32], theta: Theta = None, ignore_id: int = IGNORE_ID
) -> PseudoLabels:
    """Ensemble baseline ``E^{n,n,n}``: mean of ``(T, P, K)`` probabilities.

    label = argmax of the mean, c = max of the mean; ``votes``/``agreement``/``entropy``
    describe the individual teachers' argmax against that label; ``strongest`` is the
    teacher with the highest probability for the label.
    """
    arr = _as_probs(probs, 3, "probs")
    T = arr.shape[0]
    if not 1 <= T <= MAX_TEACHERS:
        raise DataError("probs", f"needs 1..{MAX_TEACHERS} teachers, got T={T}")
    mean = arr.mean(axis=0, dtype=np.float32)
    base = concordance(mean[None], lam=0.0)
    choice = arr.argmax(axis=2)
    votes, agreement = vote_stats(choice, base.label)
    idx = np.broadcast_to(base.label[None, :, None], (T, arr.shape[1], 1))
    on_label = np.take_along_axis(arr, idx, axis=2)
    pl = PseudoLabels(
        label=base.label,
        confidence=base.confidence,
        votes=votes,
        agreement=agreement,
        entropy=_vote_entropy(choice),
        strongest=on_label[..., 0].argmax(axis=0).astype(np.int16),
    )
    return pl if theta is None else apply_threshold(pl, theta, ignore_id, num_classes=arr.shape[2])


def teacher_disagreement(votes: NDArray[Any], n_teachers: int) -> float:
    """Teacher disagreement of a frame, the one definition the service stores and ranks by:
    the mean over its points of the share of the *other* teachers that did not vote for
    ``k*``, ``1 - (votes - 1) / (T - 1)``, in ``[0, 1]``. ``votes``: (P,) agreement counts
    ``1..T`` (``PseudoLabels.votes``). 0 for one teacher or an empty frame; with two
    teachers it is the share of points where they differ."""
    v = np.asarray(votes, dtype=np.float64).reshape(-1)
    if n_teachers <= 1 or v.size == 0:
        return 0.0
    return float(np.mean(1.0 - np.clip(v - 1.0, 0.0, n_teachers - 1) / (n_teachers - 1)))
