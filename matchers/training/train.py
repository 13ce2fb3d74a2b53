"""Train LeCoT, OANet or CNe on OANet-format dumps, as released (spec §2, §3, §5), with exact resume.

Checkpoints use the official dict (``epoch``, ``state_dict``, ``best_acc``, ``optimizer``) plus the schedule,
the RNG states and the iteration, so that N + M resumed iterations give the same weights as N + M in one go.
``model_best.pth`` is selected on ``--val-metric`` (default mAP20 without RANSAC, the released criterion; ties,
e.g. all 0 early on, are broken by the F-score); ``log.csv`` holds the training loss, learning rate and validation
metrics. A run has four parts: the data (:func:`load_data`), the optimizer with its resume
(:func:`build_state`), one step (:func:`train_step`) and validation with selection (:func:`validate_and_select`).
"""
from __future__ import annotations

import argparse
import bisect
import csv
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import matchers
from matchers.base import DeviceError, check_device
from matchers.nets._checkpoint import read_meta
from matchers.presets import CANDIDATE_KINDS, PRESETS
from matchers.pruner import bundled_weights
from matchers.protocol import RATIO_THRESHOLD
from matchers.side import CUES

from . import metrics
from .data import CorrespondenceDataset, collate, read_pairs
from .evaluate import PRUNER_PRESETS, build_model, evaluate_model, load_model, preset_kind
from .losses import LOSSES

RELEASED = {"warmup_iters": 100000, "milestones": (200000, 400000), "gamma": 0.4, "warmup_factor": 0.01,
            "total": 500000}
CSV_FIELDS = ["iteration", "loss", "cls", "geo", "lr", "skipped", "val_mAP5", "val_mAP20", "val_precision",
              "val_recall", "val_fscore", "elapsed_s", "val_mAP5_ransac", "val_mAP5_prosac"]
VAL_METRICS = ("mAP20_noransac", "mAP5_ransac", "mAP5_prosac")
"""``--val-metric``: mAP20° without a robust estimator (the released criterion), or mAP5° of the pose that OpenCV's
RANSAC or USAC's PROSAC (the pruner presets' post-step, sampling by the network's confidence) fits to the kept
matches."""
RESUME_MUST_MATCH = ("model", "candidates", "min_corr", "side")
"""Arguments that decide which pairs a run trains on: ``--resume`` refuses a checkpoint made with other values."""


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
    sides = {"sides": batch["sides"]} if net.side_channels else {}
    if name == "lecot":
        return net(batch["xs"], batch["ys"], **sides)
    return net(batch["xs"], **sides)


def load_init(net: torch.nn.Module, state: dict, source) -> None:
    """Load ``state`` into ``net``; an input embedding with fewer side channels than ``net``'s is widened with
    zero weights, so that the new cues start out ignored and the network starts as the one it was trained as."""
    own = net.state_dict()
    widened = dict(state)
    for key, value in state.items():
        if key in own and value.dim() == 4 and own[key].dim() == 4 and value.shape[0] == own[key].shape[0] \
                and value.shape[1] < own[key].shape[1] and value.shape[2:] == own[key].shape[2:]:
            pad = torch.zeros(value.shape[0], own[key].shape[1] - value.shape[1], *value.shape[2:], dtype=value.dtype)
            widened[key] = torch.cat([value, pad], dim=1)
    try:
        net.load_state_dict(widened)
    except RuntimeError as e:
        raise SystemExit(f"--init {source}: its weights do not fit {type(net).__name__} ({str(e)[:200]})") from e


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
             candidates: str = "nn", decision: str = "residual", side=(), estimator: str = "ransac",
             draws: int = 1) -> dict:
    """mAP without RANSAC (the released criterion), with ``estimator``'s pose when ``ransac``, and P/R/F on the
    validation pairs; the estimated pose's metrics keep the ``_ransac`` suffix whichever estimator fits it. With
    ``draws`` > 1 (RANSAC or PROSAC) ``mAP5_ransac`` and ``mAP20_ransac`` are the means over that many draws a pair
    of the estimator (:func:`matchers.training.evaluate.pose_draws`)."""
    was = net.training
    net.eval()
    dev = next(net.parameters()).device
    cpu = dev.type != "cpu"
    if cpu:
        net.cpu()
    rows = evaluate_model(net, name, pairs, ransac=ransac, max_corr=max_corr, rng=np.random.default_rng(0),
                          candidates=candidates, decision=decision, side=side, estimator=estimator, draws=draws)
    if cpu:
        net.to(dev)
    net.train(was)
    m = metrics.summarize(rows)
    for key in ("mAP5_ransac", "mAP20_ransac"):
        if f"{key}_draws" in m:
            m[key] = float(np.mean(m.pop(f"{key}_draws")))
    return m


@dataclass
class TrainData:
    """The training pairs of every ``--train`` file, how a batch draws from them, and the validation pairs."""

    datasets: list[CorrespondenceDataset]
    index: list[tuple[int, int]]
    probs: np.ndarray | None
    val_pairs: list[dict]

    def batch(self, size: int, num_corr: int | None, rng: np.random.Generator, device: torch.device) -> dict:
        """``size`` distinct pairs drawn by ``probs`` (uniform over all pairs without), collated on ``device``."""
        picks = rng.choice(len(self.index), size=min(size, len(self.index)), replace=False, p=self.probs)
        items = [self.datasets[self.index[k][0]][self.index[k][1]] for k in picks]
        return _to(collate(items, num_corr, rng), device)


def resolve_min_corr(a, net) -> int:
    """``--min-corr``, by default twice the network's minimum number of correspondences; below it is refused."""
    min_points = getattr(net, "min_points", 1)
    if a.min_corr is not None and a.min_corr < min_points:
        raise SystemExit(f"--min-corr {a.min_corr}: {a.model} needs at least {min_points} correspondences per pair")
    return a.min_corr if a.min_corr is not None else 2 * min_points


def load_data(a, min_corr: int) -> TrainData:
    """The ``--train`` files restricted to ``--candidates``, their sampling weights, and ``--val`` thinned."""
    datasets = [CorrespondenceDataset(f, virtual=a.model != "cne", candidates=a.candidates, min_corr=min_corr,
                                      side=a.side) for f in a.train]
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
    val_pairs = read_pairs(a.val) if a.val else []
    if a.val_pairs and len(val_pairs) > a.val_pairs:
        val_pairs = val_pairs[:: math.ceil(len(val_pairs) / a.val_pairs)]
    return TrainData(datasets, index, probs, val_pairs)


@dataclass
class State:
    """What a checkpoint holds: network, optimizer, schedule, GradScaler, batch RNG, iteration and best scores."""

    net: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: Schedule
    scaler: torch.amp.GradScaler | None
    rng: np.random.Generator
    it: int = 0
    best: float = -1.0
    best_f: float = -1.0

    def save(self, path: Path, args: dict) -> None:
        """Write the checkpoint atomically (a temporary file renamed over ``path``)."""
        state = {
            "epoch": self.it,
            "iteration": self.it,
            "state_dict": self.net.state_dict(),
            "best_acc": self.best,
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None},
            "args": args,
            "side": list(args.get("side") or []),
            "candidates": args.get("candidates"),
            "best_fscore": self.best_f,
        }
        if self.scaler is not None:
            state["scaler"] = self.scaler.state_dict()
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)


def build_state(a, net, device: torch.device, min_corr: int) -> State:
    """Adam, the schedule and (CUDA ``--amp``) a GradScaler; then ``--init`` weights or the ``--resume`` state."""
    opt = torch.optim.Adam(net.parameters(), lr=a.lr, weight_decay=0)
    sched = Schedule(a.schedule or ("released" if a.model == "lecot" else "constant"), a.lr, a.iters,
                     scale=not a.no_scale_schedule)
    scaler = torch.amp.GradScaler("cuda") if a.amp and a.device == "cuda" else None
    state = State(net, opt, sched, scaler, np.random.default_rng(a.seed))
    if a.init:
        if not a.init.exists():
            raise SystemExit(f"--init {a.init}: no such file")
        load_init(net, load_model(a.model, a.init).state_dict(), a.init)
    if a.resume:
        ck = torch.load(a.resume, map_location=device, weights_only=False)
        check_resume_args(a, ck.get("args", {}), min_corr, 2 * getattr(net, "min_points", 1))
        net.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        state.rng.bit_generator.state = ck["rng"]["numpy"]
        torch.set_rng_state(ck["rng"]["torch"])
        if ck["rng"].get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["rng"]["cuda"])
        if scaler is not None and ck.get("scaler"):
            scaler.load_state_dict(ck["scaler"])
        state.it, state.best = int(ck["iteration"]), float(ck["best_acc"])
        state.best_f = float(ck.get("best_fscore", -1.0))
    return state


def check_resume_args(a, stored: dict, min_corr: int, default_min_corr: int) -> None:
    """Refuse ``--resume`` when the checkpoint was trained with another network, candidates, ``--min-corr`` or side
    cues, or selected under another LeCoT decision (its preset's).

    A checkpoint that predates a recorded value holds what the trainer then did by default (``nn``, twice the
    minimum, no cues; the residual rule on ``nn``, residual_or_logit otherwise)."""
    given = {"model": a.model, "candidates": a.candidates, "min_corr": min_corr, "side": list(a.side)}
    defaults = {"model": a.model, "candidates": "nn", "min_corr": default_min_corr, "side": []}
    for key in RESUME_MUST_MATCH:
        was = stored.get(key)
        was = defaults[key] if was is None else was
        if was != given[key]:
            flag = "--" + key.replace("_", "-")
            raise SystemExit(f"--resume {a.resume}: the checkpoint was trained with {flag} {_shown(was)}, this "
                             f"command gives {flag} {_shown(given[key])}; resume with {flag} {_shown(was)}, or start a new run "
                             f"(--init to start from its weights)")
    if a.model == "lecot":
        kind = stored.get("candidates", "nn")
        was = stored.get("decision") or ("residual" if kind == "nn" else "residual_or_logit")
        if was != a.decision:
            raise SystemExit(f"--resume {a.resume}: the checkpoint was selected under LeCoT's decision {was}, the "
                             f"preset {a.preset} decides by {a.decision}; resume with a preset that decides by {was}, "
                             "or start a new run (--init to start from its weights)")


def _shown(value) -> str:
    return " ".join(map(str, value)) or "(none)" if isinstance(value, list) else str(value)


def train_step(state: State, a, batch: dict, loss_fn) -> tuple[float | None, dict, str]:
    """One optimizer step at ``state.it``: ``(loss, parts, "")``, or ``(None, {}, why)`` for a skipped step.

    A step whose loss or gradients are not finite, or whose eigen-solver fails, leaves the weights as they are
    (as in OANet). ``--amp`` runs the network under fp16 autocast with a GradScaler on CUDA, bf16 on the CPU.
    """
    net, opt, scaler = state.net, state.opt, state.scaler
    for g in opt.param_groups:
        g["lr"] = state.sched.lr(state.it)
    opt.zero_grad(set_to_none=True)
    try:
        if scaler is not None:
            with torch.autocast("cuda", dtype=torch.float16):
                out = forward(net, a.model, batch)
                loss, parts = loss_fn(out, batch, state.it, a.geo_warmup)
            scaler.scale(loss).backward()
            scaler.unscale_(opt)
        else:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.amp and a.device == "cpu"):
                out = forward(net, a.model, batch)
            loss, parts = loss_fn(_float(out), batch, state.it, a.geo_warmup)
            loss.backward()
    except (RuntimeError, torch.linalg.LinAlgError) as e:
        opt.zero_grad(set_to_none=True)
        return None, {}, f"{type(e).__name__}: {str(e)[:120]}"
    if not torch.isfinite(loss) or any(p.grad is not None and not torch.isfinite(p.grad).all()
                                       for p in net.parameters()):
        opt.zero_grad(set_to_none=True)
        return None, {}, ""
    if scaler is not None:
        scaler.step(opt)
        scaler.update()
    else:
        opt.step()
    return float(loss.detach()), parts, ""


class Log:
    """``log.csv``: the training loss averaged over ``--log-every`` steps, and one row per validation.

    A resumed run appends to the file; a run from iteration 0 starts it afresh.
    """

    def __init__(self, path: Path, append: bool):
        new = not (append and path.exists())
        self.file = open(path, "w" if new else "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=CSV_FIELDS)
        if new:
            self.writer.writeheader()
        self._reset()

    def _reset(self) -> None:
        self.loss, self.parts, self.n, self.skipped = 0.0, {}, 0, 0

    def add(self, loss: float | None, parts: dict) -> None:
        if loss is None:
            self.skipped += 1
            return
        self.loss += loss
        for k, v in parts.items():
            self.parts[k] = self.parts.get(k, 0.0) + v
        self.n += 1

    def write_train(self, it: int, lr: float, elapsed: float) -> float:
        """Write the mean of the steps since the last row (NaN if all were skipped); returns it."""
        n = max(self.n, 1)
        mean = self.loss / n if self.n else float("nan")
        self.row({"iteration": it, "loss": mean, "cls": self.parts.get("cls", 0.0) / n,
                  "geo": (self.parts.get("geo", 0.0) + self.parts.get("ess", 0.0)) / n, "lr": lr,
                  "skipped": self.skipped, "elapsed_s": round(elapsed, 1)})
        self._reset()
        return mean

    def row(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def validate_and_select(state: State, a, val_pairs: list[dict], log: Log, record: dict, elapsed: float) -> str:
    """Validate at ``state.it``, log the row, keep ``model_best.pth`` on (``--val-metric``, F-score); a summary."""
    if not val_pairs:
        return ""
    prosac = a.val_metric == "mAP5_prosac"
    m = validate(state.net, a.model, val_pairs, a.val_num_corr, ransac=a.val_metric != "mAP20_noransac",
                 candidates=a.candidates, decision=a.decision, side=a.side,
                 estimator="prosac" if prosac else "ransac", draws=a.val_draws)
    if prosac:
        m = {k.replace("_ransac", "_prosac"): v for k, v in m.items()}
    log.row({"val_mAP5_ransac": m.get("mAP5_ransac", ""), "val_mAP5_prosac": m.get("mAP5_prosac", ""),
             "iteration": state.it, "lr": state.sched.lr(state.it - 1),
             "elapsed_s": round(elapsed, 1), "val_mAP5": m["mAP5_noransac"], "val_mAP20": m["mAP20_noransac"],
             "val_precision": m["precision"], "val_recall": m["recall"], "val_fscore": m["fscore"]})
    if (m[a.val_metric], m["fscore"]) > (state.best, state.best_f):
        state.best, state.best_f = m[a.val_metric], m["fscore"]
        state.save(a.out / "model_best.pth", record)
    return (f"[{state.it}] val mAP5 {100 * m['mAP5_noransac']:.2f} mAP20 {100 * m['mAP20_noransac']:.2f} "
            f"P {100 * m['precision']:.1f} R {100 * m['recall']:.1f} "
            + "".join(f"{k[:4]}-{k[5:].upper()} {100 * m[k]:.2f} " for k in ("mAP5_ransac", "mAP5_prosac") if k in m)
            + f"(best {a.val_metric} {100 * state.best:.2f})")


def check_options(a) -> None:
    """Refuse ``--device cuda`` without a GPU, CPU ``--amp`` without bf16 units and ``--init`` with ``--resume``,
    naming the option."""
    try:
        check_device(a.device)
    except DeviceError as err:
        raise SystemExit(str(err)) from None
    if a.amp and a.device == "cpu" and not cpu_has_bf16():
        raise SystemExit("--amp on --device cpu needs a CPU with bf16 units (AVX512-BF16 or AMX); this one has "
                         "none, so train in fp32 (drop --amp)")
    if a.init and a.resume:
        raise SystemExit("give --init (fine-tune from weights) or --resume (continue a run), not both")


def args_record(a, min_corr: int) -> dict:
    """The arguments as stored in a checkpoint (paths as strings, ``--min-corr`` as applied)."""
    rec = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v] if isinstance(v, list) else v)
           for k, v in vars(a).items()}
    rec["min_corr"] = min_corr
    return rec


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", dest="preset", required=True, choices=PRUNER_PRESETS, metavar="PRESET",
                   help="the pruner preset to train weights for (matchers/presets.py): its network, and by default its "
                        "candidates, side cues and (LeCoT) inlier decision in validation; lecot, oanet, cne are the "
                        "networks' recommended presets, lecot-ratio etc. NN-ratio's matches, lecot-paper etc. the "
                        "papers' protocol")
    p.add_argument("--train", nargs="+", type=Path, required=True, help="one or more OANet hdf5 dumps")
    p.add_argument("--train-weights", nargs="+", type=float, default=None,
                   help="sampling weight of each --train file (default: uniform over all pairs)")
    p.add_argument("--val", type=Path, default=None)
    p.add_argument("--iters", type=int, required=True)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--num-corr", type=int, default=None, help="subsample every pair to at most this many")
    p.add_argument("--candidates", choices=sorted(CANDIDATE_KINDS), default=None,
                   help="train and validate on every 1-NN correspondence (nn), only on those passing "
                        f"ratio {RATIO_THRESHOLD} and the mutual check (ratio-mutual) or on the wide candidates "
                        "(wide); default: the preset's")
    p.add_argument("--side", nargs="*", default=None, choices=list(CUES), metavar="CUE",
                   help=f"side cues fed as extra input channels ({', '.join(CUES)}; matchers.side), recorded in "
                        "the checkpoint; --init from weights without them widens the input with zero weights; "
                        "default: those the bundled weights of the network for these candidates record (none "
                        "with --side alone)")
    p.add_argument("--min-corr", type=int, default=None,
                   help="drop training pairs with fewer correspondences (default: the network's minimum, x2)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--amp", action="store_true",
                   help="mixed precision: CUDA fp16 autocast with a GradScaler; CPU bf16 autocast (needs bf16 units)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("runs/train"))
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--geo-warmup", type=int, default=20000, help="iteration at which the geometric loss starts")
    p.add_argument("--schedule", choices=["released", "constant"], default=None,
                   help="default: released for lecot, constant for oanet/cne (as each was released)")
    p.add_argument("--no-scale-schedule", action="store_true",
                   help="use the released iteration numbers (100k warm-up, 200k/400k) instead of scaling to --iters")
    p.add_argument("--val-every", type=int, default=1000)
    p.add_argument("--val-metric", choices=VAL_METRICS, default="mAP20_noransac",
                   help="model_best.pth criterion: mAP20 without RANSAC (released), or mAP5 with RANSAC or "
                        "with PROSAC in the order of the network's confidence (the pose tables' two estimators; "
                        "PROSAC is the pruner presets' post-step)")
    p.add_argument("--val-pairs", type=int, default=None, help="validate on about K pairs spread evenly over the file")
    p.add_argument("--val-num-corr", type=int, default=None, help="subsample validation pairs to this many")
    p.add_argument("--val-draws", type=int, default=1,
                   help="with --val-metric mAP5_ransac or mAP5_prosac: the mean over this many draws a pair of the "
                        "estimator (one draw is one estimate of a random process; docs/results.md)")
    p.add_argument("--save-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--resume", type=Path, default=None,
                   help="checkpoint.pth to continue from (with the same --model, --candidates and --min-corr)")
    p.add_argument("--init", type=Path, default=None,
                   help="start from these weights (a training checkpoint or a bundled .pth) with a fresh optimizer "
                        "and schedule, i.e. fine-tune")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and checkpoint) after this wall time")
    p.add_argument("--stop-at", type=int, default=None,
                   help="interrupt at this iteration (checkpointed; continue with --resume and the same --iters)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    protocol_of(a)
    if a.val_draws < 1 or (a.val_draws > 1 and a.val_metric == "mAP20_noransac"):
        p.error(f"--val-draws {a.val_draws}: a whole number >= 1, above 1 only with --val-metric mAP5_ransac or "
                "mAP5_prosac")
    return a


def protocol_of(a) -> None:
    """Fill in what ``--model PRESET`` decides: ``a.model`` its network, and unless given, ``a.candidates`` its kind
    of candidates, ``a.side`` the side cues its bundled file records and ``a.decision`` LeCoT's inlier decision in
    validation (the preset's; OANet and CNe decide by their logit)."""
    section = PRESETS[a.preset]
    a.model = section["name"]
    if a.candidates is None:
        a.candidates = preset_kind(a.preset)
    if a.side is None:
        bundled = bundled_weights(a.model, a.candidates)
        a.side = list(read_meta(bundled).get("side") or []) if bundled.exists() else []
    a.decision = matchers.resolved(a.preset)["decision"] if a.model == "lecot" else None


def train(a) -> dict:
    """Run training; returns a summary dict (iterations done, best validation score, wall time, early stop)."""
    check_options(a)
    if a.threads:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    torch.manual_seed(a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    net = build_model(a.model, a.side).to(device)
    min_corr = resolve_min_corr(a, net)
    data = load_data(a, min_corr)
    state = build_state(a, net, device, min_corr)
    record = args_record(a, min_corr)
    log = Log(a.out / "log.csv", append=state.it > 0)
    loss_fn = LOSSES[a.model]
    t0 = time.time()
    net.train()
    bar = tqdm(total=a.iters, initial=state.it, disable=a.no_progress, desc=a.model, dynamic_ncols=True)

    def select() -> None:
        message = validate_and_select(state, a, data.val_pairs, log, record, time.time() - t0)
        if message:
            bar.write(message)

    stopped = False
    while state.it < a.iters:
        if (a.max_minutes is not None and (time.time() - t0) > 60 * a.max_minutes) or (
                a.stop_at is not None and state.it >= a.stop_at):
            stopped = True
            break
        batch = data.batch(a.batch, a.num_corr, state.rng, device)
        loss, parts, why = train_step(state, a, batch, loss_fn)
        if why:
            bar.write(f"[{state.it}] step skipped: {why}")
        log.add(loss, parts)
        state.it += 1
        bar.update(1)
        if state.it % a.log_every == 0 or state.it == a.iters:
            lr = state.sched.lr(state.it - 1)
            mean = log.write_train(state.it, lr, time.time() - t0)
            bar.set_postfix(loss=f"{0.0 if math.isnan(mean) else mean:.4f}", lr=f"{lr:.2e}")
        if state.it % a.val_every == 0 or state.it == a.iters:
            select()
        if state.it % a.save_every == 0 or state.it == a.iters:
            state.save(a.out / "checkpoint.pth", record)
    if stopped:
        bar.write(f"stopping at iteration {state.it} (--max-minutes {a.max_minutes}, --stop-at {a.stop_at})")
        if state.it % a.val_every:
            select()
        state.save(a.out / "checkpoint.pth", record)
    bar.close()
    log.close()
    if not (a.out / "model_best.pth").exists():
        state.save(a.out / "model_best.pth", record)
    summary = {"iterations": state.it, "best_acc": state.best, "wall_s": time.time() - t0, "stopped_early": stopped}
    print(f"done: {summary}", file=sys.stderr)
    return summary


def main(argv=None) -> int:
    train(parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
