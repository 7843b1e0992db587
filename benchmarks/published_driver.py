"""Time one forward pass of the published STTR implementation (a checkout outside this project).

    python benchmarks/published_driver.py --published /path/to/stereo-transformer --size 640x512 --stride 3

The published code (github.com/mli0603/stereo-transformer, Apache-2.0) is not part of endostereo;
this driver imports it from the folder given, builds its default configuration with random
weights, feeds it normalised random images the way its evaluation loop samples rows and columns
for a stride, and prints one JSON line: seconds per frame (median of the timed runs after one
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
    model = STTR(config).eval()
    left, right = torch.randn(1, 3, height, width), torch.randn(1, 3, height, width)
    offset = args.stride // 2
    cols = torch.arange(offset, width, args.stride)[None]
    rows = torch.arange(offset, height, args.stride)[None]
    inputs = NestedTensor(left, right, sampled_cols=cols, sampled_rows=rows)

    times = []
    with torch.inference_mode():
        model(inputs)
        for _ in range(args.runs):
            start = time.perf_counter()
            model(inputs)
            times.append(time.perf_counter() - start)
    print(json.dumps({
        "implementation": "published", "size": [width, height], "stride": args.stride,
        "threads": torch.get_num_threads(), "seconds_per_frame": statistics.median(times),
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, "runs": args.runs,
    }))


if __name__ == "__main__":
    main()
