"""How fast the synthetic generator makes training pairs and recordings on this machine.

    python3 benchmarks/synth_speed.py [--pairs 24] [--sizes 320x256,640x512] [--workers 2]
    python3 benchmarks/synth_speed.py --moving-only --sizes 640x512 --frames 8 --deform 5

Prints one table: pairs per second of SyntheticStereoDataset in this process and through a
DataLoader with worker processes, CPU time per pair, and frames per second of
``write_recording`` (the ``endostereo synth`` command). Then a second table: wall and CPU time
per frame of ``write_recording`` for a still scene, with ``--deform`` (breathing: the tissue's
ray-casting scene rebuilt every frame, per-frame meshes written) and with ``--deform`` plus
``--instrument-motion``. Wall time depends on what else the machine runs; the CPU column does less.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from endostereo.cli._args import size_wxh
from endostereo.synth.dataset import SyntheticStereoDataset
from endostereo.synth.recording import SynthConfig, write_recording



def _dataset_in_process(size: tuple[int, int], pairs: int) -> tuple[float, float]:
    ds = SyntheticStereoDataset(size=size, seed=0, length=pairs)
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(pairs):
        ds[i]
    return pairs / (time.perf_counter() - wall), (time.process_time() - cpu) / pairs


def _dataset_loader(size: tuple[int, int], pairs: int, workers: int) -> float:
    # Each worker gets whole scenes (8 consecutive items), as shuffle=False hands them out.
    ds = SyntheticStereoDataset(size=size, seed=1, length=pairs)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=workers, shuffle=False)
    wall = time.perf_counter()
    n = sum(len(batch["left"]) for batch in loader)
    return n / (time.perf_counter() - wall)


def _recording(size: tuple[int, int], frames: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        wall = time.perf_counter()
        write_recording(os.path.join(tmp, "rec"), SynthConfig(size=size, frames=frames, seed=0), progress=False)
        return frames / (time.perf_counter() - wall)


def _moving(size: tuple[int, int], frames: int, deform_mm: float, instrument_motion: bool) -> tuple[float, float]:
    """(wall s, CPU s) per frame of write_recording (images layout, 2 instruments, static camera)."""
    config = SynthConfig(size=size, frames=frames, seed=0, layout="images", instruments=2,
                         deform_mm=deform_mm, instrument_motion=instrument_motion)
    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = time.perf_counter(), time.process_time()
        write_recording(os.path.join(tmp, "rec"), config, progress=False)
        return (time.perf_counter() - wall) / frames, (time.process_time() - cpu) / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=24, help="pairs per measurement (multiple of 8)")
    parser.add_argument("--sizes", default="320x256,640x512", help="comma-separated WxH")
    parser.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    parser.add_argument("--frames", type=int, default=8, help="frames of the recording measurement")
    parser.add_argument("--deform", type=float, default=5.0, help="--deform of the moving-scene table, mm")
    parser.add_argument("--moving-only", action="store_true", help="only the moving-scene table")
    args = parser.parse_args()
    print(f"CPU cores: {os.cpu_count()}, load average: {', '.join(f'{v:.1f}' for v in os.getloadavg())}")
    header = f"| {'size':>9} | {'pairs/s (1 process)':>19} | {'CPU ms/pair':>11} | {f'pairs/s ({args.workers} workers)':>19} | {'synth frames/s':>14} |"
    if not args.moving_only:
        print(header)
        print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for text in ([] if args.moving_only else args.sizes.split(",")):
        size = size_wxh(text)
        rate, cpu = _dataset_in_process(size, args.pairs)
        loader_rate = _dataset_loader(size, args.pairs, args.workers)
        synth_rate = _recording(size, args.frames)
        print(f"| {text:>9} | {rate:19.2f} | {cpu * 1000:11.0f} | {loader_rate:19.2f} | {synth_rate:14.2f} |", flush=True)
    print(f"\nendostereo synth per frame, {args.frames} frames (images layout, 2 instruments):")
    print("| size | scene | wall ms/frame | CPU ms/frame |")
    print("|---|---|---|---|")
    for text in args.sizes.split(","):
        for label, deform, moving in (("still", 0.0, False), (f"--deform {args.deform:g}", args.deform, False),
                                      (f"--deform {args.deform:g} --instrument-motion", args.deform, True)):
            wall, cpu = _moving(size_wxh(text), args.frames, deform, moving)
            print(f"| {text} | {label} | {wall * 1000:.0f} | {cpu * 1000:.0f} |", flush=True)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "synth_speed")
