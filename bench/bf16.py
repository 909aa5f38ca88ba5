"""Is bf16 autocast worth it on CPU? Step time (interleaved runs) and accuracy vs float32.

    .venv/bin/python -m bench.bf16 [--steps 20]

Writes ``bench/results/bf16.json`` and ``.md``. The decision (documented in docs/ENGINE.md)
is taken from these numbers: bf16 is used only when it is both faster and as accurate.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.atomic import atomic_write_text
from models.classmap import ClassMap
from models.dataset import AugmentConfig, FrameRef, WindowDataset, augment, collate
from models.losses import student_loss
from models.networks.config import NetworkConfig
from models.networks.registry import build_network
from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset

RESULTS = Path(__file__).resolve().parent / "results"


def _ctx(bf16: bool) -> contextlib.AbstractContextManager[Any]:
    return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--work", type=Path, default=Path("bench/cache/bf16"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = args.work / "data"
    if not (data / "synth.json").is_file():
        generate_dataset(data, 1, 12, 5, SynthConfig(beams=16, columns=256))
    seq = data / "sequences" / "00"
    cm = ClassMap.builtin()
    cfg = NetworkConfig(num_classes=cm.num_classes, past=1, future=1)
    ds = WindowDataset([FrameRef(seq, i) for i in range(10)], cfg, cm)
    items = [ds[i] for i in range(10)]
    rng = np.random.default_rng(0)
    batches = [
        collate(
            [
                augment(items[i % 8], AugmentConfig(), rng),
                augment(items[(i + 1) % 8], AugmentConfig(), rng),
            ]
        )
        for i in range(args.steps)
    ]
    nets, opts = {}, {}
    for mode in (False, True):
        torch.manual_seed(0)
        nets[mode] = build_network(cfg)
        opts[mode] = torch.optim.Adam(nets[mode].parameters(), lr=5e-3)
    times: dict[bool, list[float]] = {False: [], True: []}
    losses: dict[bool, list[float]] = {False: [], True: []}
    for b in batches:  # interleaved so machine load hits both alike
        assert b.labels is not None  # labeled frames only
        for mode in (False, True):
            t0 = time.perf_counter()
            with _ctx(mode):
                logits = nets[mode](b.inp)
            loss = student_loss(logits.float(), b.labels, b.weights)
            opts[mode].zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opts[mode].step()
            times[mode].append(time.perf_counter() - t0)
            losses[mode].append(float(loss.detach()))
    # Same weights, eval: how far are bf16 logits / argmax from float32?
    net = nets[False].eval()
    held = collate([items[9]]).inp
    with torch.no_grad():
        ref = net(held)
        with _ctx(True):
            low = net(held).float()
    agree = float((ref.argmax(1) == low.argmax(1)).float().mean())
    doc = {
        "steps": args.steps,
        "median_step_s": {
            "float32": statistics.median(times[False]),
            "bf16": statistics.median(times[True]),
        },
        "speedup": statistics.median(times[False]) / statistics.median(times[True]),
        "final_loss_mean_last5": {
            "float32": float(np.mean(losses[False][-5:])),
            "bf16": float(np.mean(losses[True][-5:])),
        },
        "argmax_agreement_same_weights": agree,
        "max_abs_logit_diff": float((ref[:, 1:] - low[:, 1:]).abs().max()),  # col 0: constant
        "cpu_flags_note": "Xeon with AMX-BF16/AVX512-BF16",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "bf16.json", json.dumps(doc, indent=2) + "\n")
    md = [
        "# bf16 autocast on CPU vs float32 (T_{-1:1}, batch 2, 16x256 synthetic scans)",
        "",
        "| | float32 | bf16 |",
        "|---|---|---|",
        f"| median step (s) | {doc['median_step_s']['float32']:.3f} | "
        f"{doc['median_step_s']['bf16']:.3f} |",
        f"| mean loss, last 5 of {args.steps} steps | "
        f"{doc['final_loss_mean_last5']['float32']:.3f} | "
        f"{doc['final_loss_mean_last5']['bf16']:.3f} |",
        "",
        f"Same-weights argmax agreement: {agree:.4f}; max |logit diff| "
        f"{doc['max_abs_logit_diff']:.3f}; speed-up {doc['speedup']:.2f}x.",
        "",
    ]
    atomic_write_text(RESULTS / "bf16.md", "\n".join(md))
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
