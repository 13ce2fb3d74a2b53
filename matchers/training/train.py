"""Train LeCoT, OANet or CNe on OANet-format dumps, as released (spec §2, §3, §5), with exact resume.

Checkpoints use the official dict (``epoch``, ``state_dict``, ``best_acc``, ``optimizer``) plus the schedule,
the RNG states and the iteration, so that N + M resumed iterations give the same weights as N + M in one go.
``model_best.pth`` is selected on validation mAP20 without RANSAC (the released criterion; ties, e.g. all 0 early
on, are broken by the F-score); ``log.csv`` holds the training loss, learning rate and validation metrics.
"""
from __future__ import annotations

import argparse
import bisect
import csv
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from matchers.lecot import LeCoT

from . import metrics
from .data import CorrespondenceDataset, collate, read_pairs
from .evaluate import build_model, evaluate_model, load_model
from .losses import LOSSES

RELEASED = {"warmup_iters": 100000, "milestones": (200000, 400000), "gamma": 0.4, "warmup_factor": 0.01,
            "total": 500000}
CSV_FIELDS = ["iteration", "loss", "cls", "geo", "lr", "skipped", "val_mAP5", "val_mAP20", "val_precision",
              "val_recall", "val_fscore", "elapsed_s", "val_mAP5_ransac"]
VAL_METRICS = ("mAP20_noransac", "mAP5_ransac")


class Schedule:
    """LeCoT's WarmupMultiStepLR (linear warm-up from 0.01×, ×0.4 at the milestones) or a constant LR.

    With ``scale`` the released iteration numbers are scaled by ``iters / 500000``.
    """

    def __init__(self, kind: str, base_lr: float, iters: int, scale: bool = True):
        self.kind, self.base_lr = kind, base_lr
        f = iters / RELEASED["total"] if scale else 1.0
        self.warmup_iters = max(1, int(round(RELEASED["warmup_iters"] * f)))
        self.milestones = [int(round(m * f)) for m in RELEASED["milestones"]]

    def lr(self, step: int) -> float:
        if self.kind == "constant":
            return self.base_lr
        warm = 1.0
        if step < self.warmup_iters:
            alpha = step / self.warmup_iters
            warm = RELEASED["warmup_factor"] * (1 - alpha) + alpha
        return self.base_lr * warm * RELEASED["gamma"] ** bisect.bisect_right(self.milestones, step)

    def state_dict(self) -> dict:
        return {"kind": self.kind, "base_lr": self.base_lr, "warmup_iters": self.warmup_iters,
                "milestones": list(self.milestones)}

    def load_state_dict(self, s: dict) -> None:
        self.kind, self.base_lr = s["kind"], s["base_lr"]
        self.warmup_iters, self.milestones = s["warmup_iters"], list(s["milestones"])


def forward(net, name: str, batch: dict) -> dict:
    if name == "lecot":
        return net(batch["xs"], batch["ys"])
    return net(batch["xs"])


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic units (AVX512-BF16 or AMX), where bf16 autocast can pay off."""
    cpu = getattr(torch, "cpu", None)
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, f, lambda: False)()) for f in probes)


def _float(out):
    """Network outputs cast back to fp32, so that losses and eigen-solvers run in full precision."""
    if isinstance(out, torch.Tensor):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, dict):
        return {k: _float(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(_float(v) for v in out)
    return out


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) for k, v in batch.items()}


def validate(net, name: str, pairs: list[dict], max_corr: int | None, ransac: bool = False,
             candidates: str = "nn", decision: str = "residual") -> dict:
    """mAP without RANSAC (the released criterion), with RANSAC when asked, and P/R/F on the validation pairs."""
    was = net.training
    net.eval()
    dev = next(net.parameters()).device
    cpu = dev.type != "cpu"
    if cpu:
        net.cpu()
    rows = evaluate_model(net, name, pairs, ransac=ransac, max_corr=max_corr, rng=np.random.default_rng(0),
                          candidates=candidates, decision=decision)
    if cpu:
        net.to(dev)
    net.train(was)
    return metrics.summarize(rows)


def save_checkpoint(path: Path, net, opt, sched: Schedule, it: int, best: float, rng: np.random.Generator,
                    args: dict, extra: dict | None = None) -> None:
    state = {
        "epoch": it,
        "iteration": it,
        "state_dict": net.state_dict(),
        "best_acc": best,
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "rng": {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
        "args": args,
    }
    if extra:
        state.update(extra)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, choices=["lecot", "oanet", "cne"])
    p.add_argument("--train", nargs="+", type=Path, required=True, help="one or more OANet hdf5 dumps")
    p.add_argument("--train-weights", nargs="+", type=float, default=None,
                   help="sampling weight of each --train file (default: uniform over all pairs)")
    p.add_argument("--val", type=Path, default=None)
    p.add_argument("--iters", type=int, required=True)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--num-corr", type=int, default=None, help="subsample every pair to at most this many")
    p.add_argument("--candidates", choices=["nn", "ratio-mutual"], default="nn",
                   help="train and validate on every 1-NN correspondence (the papers) or only on those passing ratio "
                        "0.8 and the mutual check (what the localization matcher gives a pruner)")
    p.add_argument("--min-corr", type=int, default=None,
                   help="drop training pairs with fewer correspondences (default: the network's minimum, x2)")
    p.add_argument("--val-decision", choices=["residual", "logit", "residual_or_logit"], default=None,
                   help="LeCoT's inlier decision during validation (default: the paper's residual rule with --candidates "
                        "nn, as every earlier period; the matcher's default decision with ratio-mutual)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--amp", action="store_true",
                   help="mixed precision: CUDA fp16 autocast with a GradScaler; CPU bf16 autocast (needs bf16 units)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/train"))
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--geo-warmup", type=int, default=20000, help="iteration at which the geometric loss starts")
    p.add_argument("--schedule", choices=["released", "constant"], default=None,
                   help="default: released for lecot, constant for oanet/cne")
    p.add_argument("--no-scale-schedule", action="store_true",
                   help="use the released iteration numbers (100k warm-up, 200k/400k) instead of scaling to --iters")
    p.add_argument("--val-every", type=int, default=1000)
    p.add_argument("--val-metric", choices=VAL_METRICS, default="mAP20_noransac",
                   help="model_best.pth criterion: mAP20 without RANSAC (released) or mAP5 with RANSAC "
                        "(what the localization and pose tables use)")
    p.add_argument("--val-pairs", type=int, default=None, help="validate on about K pairs spread evenly over the file")
    p.add_argument("--val-num-corr", type=int, default=None, help="subsample validation pairs to this many")
    p.add_argument("--save-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--resume", type=Path, default=None, help="checkpoint.pth to continue from")
    p.add_argument("--init", type=Path, default=None,
                   help="start from these weights (a training checkpoint or a bundled .pth) with a fresh optimizer "
                        "and schedule, i.e. fine-tune")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and checkpoint) after this wall time")
    p.add_argument("--stop-at", type=int, default=None,
                   help="interrupt at this iteration (checkpointed; continue with --resume and the same --iters)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def train(a) -> dict:
    """Run training; returns a summary dict (iterations done, best validation mAP20, wall time)."""
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda was requested but no CUDA GPU is available (torch.cuda.is_available() "
                         "is False); use --device cpu")
    if a.amp and a.device == "cpu" and not cpu_has_bf16():
        raise SystemExit("--amp on --device cpu needs a CPU with bf16 units (AVX512-BF16 or AMX); this one has "
                         "none, so train in fp32 (drop --amp)")
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    a.out.mkdir(parents=True, exist_ok=True)

    net = build_model(a.model).to(device)
    min_points = getattr(net, "min_points", 1)
    if a.min_corr is not None and a.min_corr < min_points:
        raise SystemExit(f"--min-corr {a.min_corr}: {a.model} needs at least {min_points} correspondences per pair")
    min_corr = a.min_corr if a.min_corr is not None else 2 * min_points
    datasets = [CorrespondenceDataset(f, virtual=a.model != "cne", candidates=a.candidates, min_corr=min_corr)
                for f in a.train]
    for f, ds in zip(a.train, datasets):
        if len(ds) == 0:
            raise SystemExit(f"--train {f}: no pair has {min_corr} or more correspondences with --candidates "
                             f"{a.candidates} (lower --min-corr or drop the file)")
    index = [(d, i) for d, ds in enumerate(datasets) for i in range(len(ds))]
    probs = None
    if a.train_weights:
        if len(a.train_weights) != len(datasets):
            raise SystemExit("give one --train-weights value per --train file")
        probs = np.array([a.train_weights[d] / len(datasets[d]) for d, _ in index])
        probs = probs / probs.sum()
    val_decision = a.val_decision or ("residual" if a.candidates == "nn" else LeCoT.default_conf["decision"])
    val_pairs = read_pairs(a.val) if a.val else []
    if a.val_pairs and len(val_pairs) > a.val_pairs:
        val_pairs = val_pairs[:: math.ceil(len(val_pairs) / a.val_pairs)]
    opt = torch.optim.Adam(net.parameters(), lr=a.lr, weight_decay=0)
    sched = Schedule(a.schedule or ("released" if a.model == "lecot" else "constant"), a.lr, a.iters,
                     scale=not a.no_scale_schedule)
    scaler = torch.amp.GradScaler("cuda") if a.amp and a.device == "cuda" else None
    cpu_amp = a.amp and a.device == "cpu"
    loss_fn = LOSSES[a.model]
    start, best, best_f = 0, -1.0, -1.0
    if a.init and a.resume:
        raise SystemExit("give --init (fine-tune from weights) or --resume (continue a run), not both")
    if a.init:
        if not a.init.exists():
            raise SystemExit(f"--init {a.init}: no such file")
        net.load_state_dict(load_model(a.model, a.init).state_dict())
    if a.resume:
        ck = torch.load(a.resume, map_location=device, weights_only=False)
        net.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        rng.bit_generator.state = ck["rng"]["numpy"]
        torch.set_rng_state(ck["rng"]["torch"])
        if ck["rng"].get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["rng"]["cuda"])
        if scaler is not None and ck.get("scaler"):
            scaler.load_state_dict(ck["scaler"])
        start, best = int(ck["iteration"]), float(ck["best_acc"])
        best_f = float(ck.get("best_fscore", -1.0))

    args_rec = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v] if isinstance(v, list) else v)
                for k, v in vars(a).items()}
    log_path = a.out / "log.csv"
    new_log = not log_path.exists() or start == 0
    logf = open(log_path, "w" if new_log else "a", newline="")
    log = csv.DictWriter(logf, fieldnames=CSV_FIELDS)
    if new_log:
        log.writeheader()

    t0 = time.time()
    net.train()
    acc_loss, acc_parts, acc_n, skipped = 0.0, {}, 0, 0
    it = start
    bar = tqdm(total=a.iters, initial=start, disable=a.no_progress, desc=a.model, dynamic_ncols=True)

    def ckpt_extra():
        extra = {"best_fscore": best_f}
        if scaler is not None:
            extra["scaler"] = scaler.state_dict()
        return extra

    def run_val(it_done: int) -> None:
        nonlocal best, best_f
        if not val_pairs:
            return
        m = validate(net, a.model, val_pairs, a.val_num_corr, ransac=a.val_metric == "mAP5_ransac",
                     candidates=a.candidates, decision=val_decision)
        row = {"val_mAP5_ransac": m.get("mAP5_ransac", ""), "iteration": it_done, "lr": sched.lr(it_done - 1),
               "elapsed_s": round(time.time() - t0, 1),
               "val_mAP5": m["mAP5_noransac"], "val_mAP20": m["mAP20_noransac"], "val_precision": m["precision"],
               "val_recall": m["recall"], "val_fscore": m["fscore"]}
        log.writerow(row)
        logf.flush()
        if (m[a.val_metric], m["fscore"]) > (best, best_f):
            best, best_f = m[a.val_metric], m["fscore"]
            save_checkpoint(a.out / "model_best.pth", net, opt, sched, it_done, best, rng, args_rec, ckpt_extra())
        bar.write(f"[{it_done}] val mAP5 {100 * m['mAP5_noransac']:.2f} mAP20 {100 * m['mAP20_noransac']:.2f} "
                  f"P {100 * m['precision']:.1f} R {100 * m['recall']:.1f} "
                  + (f"mAP5-RANSAC {100 * m['mAP5_ransac']:.2f} " if "mAP5_ransac" in m else "")
                  + f"(best {a.val_metric} {100 * best:.2f})")

    stopped = False
    while it < a.iters:
        if (a.max_minutes is not None and (time.time() - t0) > 60 * a.max_minutes) or (
                a.stop_at is not None and it >= a.stop_at):
            stopped = True
            break
        lr = sched.lr(it)
        for g in opt.param_groups:
            g["lr"] = lr
        picks = rng.choice(len(index), size=min(a.batch, len(index)), replace=False, p=probs)
        items = [datasets[index[k][0]][index[k][1]] for k in picks]
        batch = _to(collate(items, a.num_corr, rng), device)
        opt.zero_grad(set_to_none=True)
        ok = True
        try:
            if scaler is not None:
                with torch.autocast("cuda", dtype=torch.float16):
                    out = forward(net, a.model, batch)
                    loss, parts = loss_fn(out, batch, it, a.geo_warmup)
                scaler.scale(loss).backward()
                scaler.unscale_(opt)
            else:
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cpu_amp):
                    out = forward(net, a.model, batch)
                loss, parts = loss_fn(_float(out), batch, it, a.geo_warmup)
                loss.backward()
        except (RuntimeError, torch.linalg.LinAlgError) as e:
            bar.write(f"[{it}] step skipped: {type(e).__name__}: {str(e)[:120]}")
            ok, loss, parts = False, torch.tensor(float("nan")), {}
        if ok and (not torch.isfinite(loss) or any(
                p.grad is not None and not torch.isfinite(p.grad).all() for p in net.parameters())):
            ok = False
        if ok:
            if scaler is not None:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
            acc_loss += float(loss.detach())
            for k, v in parts.items():
                acc_parts[k] = acc_parts.get(k, 0.0) + v
            acc_n += 1
        else:
            skipped += 1
            opt.zero_grad(set_to_none=True)
        it += 1
        bar.update(1)
        if it % a.log_every == 0 or it == a.iters:
            n = max(acc_n, 1)
            log.writerow({"iteration": it, "loss": acc_loss / n if acc_n else float("nan"),
                          "cls": acc_parts.get("cls", 0.0) / n,
                          "geo": (acc_parts.get("geo", 0.0) + acc_parts.get("ess", 0.0)) / n, "lr": lr,
                          "skipped": skipped, "elapsed_s": round(time.time() - t0, 1)})
            logf.flush()
            bar.set_postfix(loss=f"{acc_loss / n:.4f}", lr=f"{lr:.2e}")
            acc_loss, acc_parts, acc_n, skipped = 0.0, {}, 0, 0
        if it % a.val_every == 0 or it == a.iters:
            run_val(it)
        if it % a.save_every == 0 or it == a.iters:
            save_checkpoint(a.out / "checkpoint.pth", net, opt, sched, it, best, rng, args_rec, ckpt_extra())
    if stopped:
        bar.write(f"stopping at iteration {it} (--max-minutes {a.max_minutes}, --stop-at {a.stop_at})")
        if it % a.val_every:
            run_val(it)
        save_checkpoint(a.out / "checkpoint.pth", net, opt, sched, it, best, rng, args_rec, ckpt_extra())
    bar.close()
    logf.close()
    if not (a.out / "model_best.pth").exists():
        save_checkpoint(a.out / "model_best.pth", net, opt, sched, it, best, rng, args_rec, ckpt_extra())
    wall = time.time() - t0
    summary = {"iterations": it, "best_acc": best, "wall_s": wall, "stopped_early": stopped}
    print(f"done: {summary}", file=sys.stderr)
    return summary


def main(argv=None) -> int:
    train(parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
