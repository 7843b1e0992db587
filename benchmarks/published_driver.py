"""Time one forward pass of the published STTR implementation (a checkout outside this project).

    python benchmarks/published_driver.py --published /path/to/stereo-transformer --size 640x512 --stride 3

The published code (github.com/mli0603/stereo-transformer, Apache-2.0) is not part of endostereo;
this driver imports it from the folder given, builds its default configuration with random
weights, feeds it the pair `endostereo bench sttr` times (normalised, with rows and columns
sampled for the stride as its evaluation loop does), and prints one JSON line: seconds per frame (median of the timed runs after one
warm-up) and the process's peak resident set size. `benchmarks/sttr_vs_published.py` runs it
beside `endostereo bench sttr`.

The published modules import two pure-Python layers from torchvision (`BasicBlock`,
`_DenseBlock`). Where no working torchvision is installed (a CUDA build of it fails to import
next to CPU torch), `--torchvision-src` names an unpacked torchvision source tree whose `models`
package is loaded without torchvision's compiled operators.
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
import types
import warnings
from pathlib import Path


def _import_torchvision(source: Path | None) -> None:
    try:
        import torchvision  # noqa: F401
    except Exception:
        if source is None:
            raise SystemExit("torchvision does not import; pass --torchvision-src DIR (an unpacked torchvision)")
        sys.modules.pop("torchvision", None)
        package = types.ModuleType("torchvision")
        package.__path__ = [str(source)]
        sys.modules["torchvision"] = package


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--published", type=Path, required=True, help="checkout of mli0603/stereo-transformer")
    parser.add_argument("--torchvision-src", type=Path, default=None)
    parser.add_argument("--size", default="640x512", help="WxH")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--train", action="store_true",
                        help="time a training step (forward, the published criterion, backward) instead of inference")
    parser.add_argument("--batch", type=int, default=2, help="training batch (with --train)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    args = parser.parse_args()

    _import_torchvision(args.torchvision_src)
    sys.path.insert(0, str(args.published))
    import torch
    from module.sttr import STTR
    from utilities.misc import NestedTensor

    warnings.filterwarnings("ignore", message=".*use_reentrant.*")
    warnings.filterwarnings("ignore", message="None of the inputs have requires_grad.*")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = types.SimpleNamespace(channel_dim=128, position_encoding="sine1d_rel", num_attn_layers=6, nheads=8,
                                   regression_head="ot", context_adjustment_layer="cal", cal_num_blocks=8,
                                   cal_feat_dim=16, cal_expansion_ratio=4)
    model = STTR(config)
    if args.train:
        _time_training_step(model, args, width, height)
        return
    device = torch.device(args.device)
    model.to(device).eval()
    # The pair `endostereo bench sttr` times (a random image and its shifted copy), normalised as
    # the published evaluation does.
    from endostereo.benchmarking import peak_gpu_gb, random_stereo_pair, synchronize
    from endostereo.sttr.predict import normalise

    left, right = (normalise(img, device) for img in random_stereo_pair((width, height)))
    offset = args.stride // 2
    cols = torch.arange(offset, width, args.stride)[None]
    rows = torch.arange(offset, height, args.stride)[None]
    inputs = NestedTensor(left, right, sampled_cols=cols.to(device), sampled_rows=rows.to(device))

    times = []
    with torch.inference_mode():
        model(inputs)
        for _ in range(args.runs):
            synchronize(device)
            start = time.perf_counter()
            model(inputs)
            synchronize(device)
            times.append(time.perf_counter() - start)
    print(json.dumps({
        "implementation": "published", "size": [width, height], "stride": args.stride,
        "threads": torch.get_num_threads(), "seconds_per_frame": statistics.median(times),
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "runs": args.runs,
        "device": args.device, "peak_gpu_gb": peak_gpu_gb(args.device),
    }))


def _time_training_step(model, args, width: int, height: int) -> None:
    """The published training step as its ``forward_pass`` runs it (gradient checkpointing in its
    transformer, its criterion with the default loss weights), on the batch endostereo's own
    training-step benchmark uses (``endostereo.benchmarking.synthetic_training_batch``)."""
    import torch
    from module.loss import Criterion
    from utilities.misc import NestedTensor

    from endostereo.benchmarking import peak_gpu_gb, synchronize, synthetic_training_batch

    device = torch.device(args.device)
    model.to(device).train()
    criterion = Criterion(3, -1, {"rr": 1.0, "l1_raw": 1.0, "l1": 1.0, "occ_be": 1.0})
    data = {k: v.to(device) for k, v in synthetic_training_batch((width, height), args.batch).items()}
    offset = args.stride // 2
    cols = torch.arange(offset, width, args.stride, device=device)[None]
    rows = torch.arange(offset, height, args.stride, device=device)[None]

    def step() -> float:
        synchronize(device)
        start = time.perf_counter()
        model.zero_grad(set_to_none=True)
        # One sample at a time, gradients accumulating: the published transformer splits the left
        # and right features at H instead of N x H (module/transformer.py), so a batch of more
        # than one image fails there. The work of a batch of B is B such passes.
        for i in range(args.batch):
            sample = {k: v[i:i + 1] for k, v in data.items()}
            inputs = NestedTensor(sample["left"], sample["right"], sampled_cols=cols, sampled_rows=rows,
                                  disp=sample["disp"], occ_mask=sample["occ_mask"],
                                  occ_mask_right=sample["occ_mask_right"])
            losses = criterion(inputs, model(inputs))
            (losses["aggregated"] / args.batch).backward()
        synchronize(device)
        return time.perf_counter() - start

    step()
    times = [step() for _ in range(args.runs)]
    print(json.dumps({
        "implementation": "published", "what": "training step", "size": [width, height], "batch": args.batch,
        "stride": args.stride, "threads": torch.get_num_threads(), "seconds_per_step": statistics.median(times),
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "runs": args.runs,
        "device": args.device, "peak_gpu_gb": peak_gpu_gb(args.device),
    }))


if __name__ == "__main__":
    main()
