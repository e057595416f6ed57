"""`needle bench tracker`: parameters, FLOPs per frame, end-to-end Tracker.track frames/s, time split
(backbone / heads / scan / prediction head / crop + decode + rest), the fast-vs-reference selective-scan
speed ratio at the paper's sizes, and forward + backward time of one training batch.

Weights are random (speed does not depend on them). Frames are synthetic 492 x 856 speckle images
(the paper's frame size); the tip box is 24 x 24 px. Re-detection is off: random weights are never
confident, so it would run every few frames (up to 6 extra forward passes each), which a tracker that
holds the tip does not. End to end, the tracker runs with `--threads` CPU
threads (TrackerConfig.threads: torch intra-op and the numba scan, perception/threads.py) and, in the
same run and interleaved block by block so that a change of machine load hits all alike, with the other
count of 1 / 2 threads and with the per-submap SSMX-Corr layout: ratios between them are the figures
to compare, the absolute frames/s depend on what else the shared machine runs (the load average is
reported).
"""
from __future__ import annotations

import argparse
import os
import resource
import time
from contextlib import contextmanager

import numpy as np
import torch

PAPER_SCAN = dict(rows=9, groups=4, channels=256, length=60 + 2 * 144, state=16)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("lite", "paper", "all"), default="all",
                        help="model preset(s) to measure (default: all)")
    parser.add_argument("--frames", type=int, default=None, metavar="N",
                        help="frames per end-to-end measurement (default 100 lite / 10 paper; fewer with --quick)")
    parser.add_argument("--train-batch", type=int, default=16, metavar="B",
                        help="batch size of the timed training step (lite; the paper preset uses 2)")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="the tracker's CPU threads, torch and the numba scan (default: TrackerConfig's, 2 where the machine has 2 cores); "
                             "the other of 1 / 2 is measured in the same run")


class _Stopwatch:
    """Accumulates wall time of modules via forward hooks (synchronising CUDA when needed)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.totals: dict[str, float] = {}
        self._starts: dict[int, float] = {}
        self._handles = []

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def attach(self, name: str, module: torch.nn.Module) -> None:
        def pre(mod, _inputs):
            self._sync()
            self._starts[id(mod)] = time.perf_counter()

        def post(mod, _inputs, _output):
            self._sync()
            self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - self._starts.pop(id(mod))

        self._handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def detach(self):
        for handle in self._handles:
            handle.remove()


def _frames(count: int, seed: int):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (492, 856), dtype=np.uint8)
    for k in range(count):
        image = np.roll(base, k, axis=1)   # a moving pattern, cheap to make
        yield image, k / 30.0


def _scan_ratio(device: torch.device, repeats: int) -> dict:
    from needle.perception.scan import selective_scan
    p = PAPER_SCAN
    gen = torch.Generator().manual_seed(0)
    channels = p["groups"] * p["channels"]
    u = torch.randn(p["rows"], channels, p["length"], generator=gen)
    delta = torch.nn.functional.softplus(torch.randn(p["rows"], channels, p["length"], generator=gen) - 2)
    A = -torch.exp(torch.log(torch.arange(1, p["state"] + 1.0))).repeat(channels, 1)
    B = torch.randn(p["rows"], p["groups"], p["state"], p["length"], generator=gen)
    C = torch.randn(p["rows"], p["groups"], p["state"], p["length"], generator=gen)
    D = torch.ones(channels)
    args = [t.to(device) for t in (u, delta, A, B, C, D)]
    fast_backend = "cuda" if device.type == "cuda" else "cpu"

    def timed(backend, n):
        selective_scan(*args, backend=backend)   # warm-up (JIT compile / cache load)
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(n):
            selective_scan(*args, backend=backend)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - start) / n

    result = {"sizes": f"{p['rows']} submaps x {p['groups']} directions x {p['channels']} channels x "
                       f"{p['length']} tokens x state {p['state']}"}
    try:
        fast = timed(fast_backend, max(repeats, 3))
    except RuntimeError as exc:             # e.g. CUDA without mamba_ssm
        result["fast_backend"] = f"{fast_backend}: unavailable ({exc})"
        return result
    reference = timed("reference", max(repeats // 3, 1))
    result.update({"fast_backend": fast_backend, "fast_ms": fast * 1e3, "reference_ms": reference * 1e3,
                   "speedup": reference / fast})
    return result


def _flops(model, state, search, motion) -> float | None:
    try:
        from torch.utils.flop_counter import FlopCounterMode
    except ImportError:
        return None
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.track_maps(state, search, motion)
    return float(counter.get_total_flops())


def _scan_flops(config) -> float:
    """Analytic: per (sequence, channel, token, state) one exp + 3 multiply-adds ~ 8 flops; the numba /
    CUDA kernels are invisible to torch's FLOP counter."""
    if config.correlation != "ssm":
        return 0.0
    sequences, tokens = config.scan_sequences
    return 8.0 * sequences * config.inner * tokens * config.state * config.heads


def _interleaved(trackers: dict, stream, frames: int, blocks: int = 5) -> dict[str, tuple[np.ndarray, float]]:
    """Each tracker's end-to-end latencies (`frames` each, taken in alternating blocks) and the CPU time
    of the process (all its threads) per frame."""
    latencies: dict[str, list[float]] = {key: [] for key in trackers}
    cpu = dict.fromkeys(trackers, 0.0)
    block = max(frames // blocks, 1)
    while len(latencies[next(iter(trackers))]) < frames:
        for key, tracker in trackers.items():
            count = min(block, frames - len(latencies[key]))
            start = time.process_time()
            latencies[key] += [tracker.track(next(stream)[0]).latency for _ in range(count)]
            cpu[key] += time.process_time() - start
    return {key: (np.array(values), cpu[key] / len(values)) for key, values in latencies.items()}


def _speed(latencies: np.ndarray, cpu_per_frame: float) -> dict:
    # CPU time per frame: with one thread, about the latency on an idle core however loaded the machine
    # is; with more, spinning threads show up in it
    return {"frames_per_s": float(len(latencies) / latencies.sum()),
            "frames_per_s_at_median_latency": float(1.0 / np.median(latencies)),
            "latency_ms": {"median": float(np.median(latencies)) * 1e3,
                           "p90": float(np.percentile(latencies, 90)) * 1e3, "min": float(latencies.min()) * 1e3},
            "cpu_ms_per_frame": cpu_per_frame * 1e3}


def _bench_preset(name: str, device: torch.device, frames: int, train_batch: int, seed: int,
                  threads: int) -> dict:
    from needle.perception.model import build_model, preset
    from needle.perception.threads import OPENMP_PASSIVE, torch_threads_for
    from needle.perception.tracker import Tracker, TrackerConfig

    config = preset(name)
    torch.manual_seed(seed)
    model = build_model(config)

    def make_tracker(model, threads):
        return Tracker(model, TrackerConfig(device=str(device), threads=threads, redetect=False))

    tracker = make_tracker(model, threads)
    sequences, tokens = config.scan_sequences
    out: dict = {"parameters": sum(p.numel() for p in model.parameters()),
                 "search_px": config.search_size, "template_px": config.template_size,
                 "heads": config.heads, "C": config.dim, "state": config.state, "xcorr_scan": config.xcorr_scan,
                 "tokens_per_sequence": tokens, "sequences_per_head": sequences}
    stream = _frames(5 * frames + 12, seed)
    image, t = next(stream)
    tracker.init(image, (400.0, 200.0, 24.0, 24.0))
    search = torch.rand(1, config.in_channels, config.search_size, config.search_size, device=device)
    motion = torch.zeros(1, config.motion_length, 2, device=device)
    counted = _flops(model, tracker._template_state, search, motion)
    if counted is not None:
        out["gflops_per_frame_torch_ops"] = counted / 1e9
    out["gflops_per_frame_scan_analytic"] = _scan_flops(config) / 1e9
    # Pass 1, no hooks: end-to-end Tracker.track (crop + forward + decode). The main figure is the
    # tracker at `threads`; beside it, interleaved, the other thread count and (SSMX-Corr models) the
    # per-submap layout, built from the same seed.
    trackers = {"main": tracker}
    other = 2 if threads == 1 else 1
    if device.type == "cpu":
        trackers[f"threads_{other}"] = make_tracker(model, other)
    if config.correlation == "ssm":
        torch.manual_seed(seed)
        per_submap = build_model(preset(name, xcorr_scan="per_submap"))
        trackers["per_submap"] = make_tracker(per_submap, threads)
    for key, each in trackers.items():
        if each is not tracker:
            each.init(image, (400.0, 200.0, 24.0, 24.0))
        for _ in range(2):                  # warm-up
            each.track(next(stream)[0])
    latencies = _interleaved(trackers, stream, frames)
    main = _speed(*latencies.pop("main"))
    out.update(threads=threads, torch_threads=torch_threads_for(threads) if device.type == "cpu" else None,
               openmp_passive=OPENMP_PASSIVE, **main)
    for key, values in latencies.items():
        speed = _speed(*values)
        speed["median_latency_ratio_to_main"] = speed["latency_ms"]["median"] / main["latency_ms"]["median"]
        out[key] = speed
    # Pass 2, module hooks: where the time goes (hooks add a little overhead; CUDA is synchronised).
    watch = _Stopwatch(device)
    watch.attach("backbone", model.backbone)
    for head in model.heads:
        watch.attach("heads_total", head)
        if hasattr(head.corr, "scan"):
            watch.attach("scan", head.corr.scan)
    watch.attach("prediction_head", model.predict)
    split_latency = [tracker.track(next(stream)[0]).latency for _ in range(frames)]
    watch.detach()
    n = len(split_latency)
    split = {key: value / n * 1e3 for key, value in watch.totals.items()}
    heads = split.pop("heads_total", 0.0)
    scan = split.get("scan", 0.0)
    per_frame = float(np.mean(split_latency)) * 1e3
    out["time_split_ms"] = {"per_frame": per_frame, "backbone": split.get("backbone", 0.0),
                            "heads_without_scan": heads - scan, "scan": scan,
                            "prediction_head": split.get("prediction_head", 0.0),
                            "crop_decode_other": per_frame - split.get("backbone", 0.0) - heads
                            - split.get("prediction_head", 0.0)}
    if train_batch > 0:
        out["train_step"] = _train_step(model, config, device, train_batch if name == "lite" else 2)
    return out


def _train_step(model, config, device, batch: int) -> dict:
    """Forward + backward + AdamW step of one batch (random data, a placeholder loss)."""
    model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
    template = torch.rand(batch, config.in_channels, config.template_size, config.template_size, device=device)
    search = torch.rand(batch, config.in_channels, config.search_size, config.search_size, device=device)
    motion = torch.randn(batch, config.motion_length, 2, device=device)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        maps = model(template, search, motion)
        loss = maps["score"].sigmoid().mean() + maps["size"].mean() + maps["offset"].mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    model.eval()
    step = min(times[1:])
    return {"batch": batch, "s_per_batch": step, "samples_per_s": batch / step}


@contextmanager
def _threads(count: int):
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def run(args: argparse.Namespace) -> dict:
    from needle.perception.tracker import TrackerConfig

    quick = bool(getattr(args, "quick", False))
    names = ("lite", "paper") if getattr(args, "preset", "all") == "all" else (args.preset,)
    frames_arg = getattr(args, "frames", None)
    train_batch = getattr(args, "train_batch", 16)
    seed = getattr(args, "seed", 0)
    threads = getattr(args, "threads", None) or TrackerConfig().threads
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    figures: dict = {"threads": threads,
                     # the machine is shared: the load average says how much other work competed
                     "load_average_1min_start": os.getloadavg()[0]}
    # the scan ratio and the training step run with torch on `threads` threads as well
    with _threads(threads):
        for device in devices:
            per_device: dict = {}
            for name in names:
                frames = frames_arg or ((20 if name == "lite" else 3) if quick else (100 if name == "lite" else 10))
                if device.type == "cuda" and frames_arg is None:
                    frames *= 5
                per_device[name] = _bench_preset(name, device, frames, 0 if quick else train_batch, seed, threads)
            per_device["scan_paper_sizes"] = _scan_ratio(device, 2 if quick else 6)
            figures[device.type] = per_device
    figures["load_average_1min_end"] = os.getloadavg()[0]
    figures["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return figures
