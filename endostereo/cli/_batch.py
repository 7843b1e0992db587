"""The batch path of ``endostereo reconstruct`` (several CASEs, a glob, a list file, or
``--ray``): its flags, and the call to :func:`endostereo.batch.run_batch`."""
from __future__ import annotations

import argparse

from endostereo.batch import BatchOptions, is_batch_spec, run_batch
from endostereo.cli import CliError

#: Namespace entries this module adds (not reconstruct settings).
DESTS = ("ray", "retries", "cpus_per_case", "gpus_per_case", "num_cpus")

EPILOG = """
batch (several cases on a Ray cluster, outputs in OUT/<case name>/, summary in OUT/batch.json):
  endostereo reconstruct 'archive/*' --out results/ --ray          # Ray on this machine's cores
  endostereo reconstruct cases.txt --out /nfs/results --ray auto   # the cluster 'ray start' joined
  endostereo reconstruct a/ b/ c/ --out results/ --ray head:6379 --matcher sgbm --retries 1
  Running the same command again skips finished cases and resumes the others; see docs/batch.md.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = BatchOptions()
    g = parser.add_argument_group("batch (several cases; docs/batch.md)")
    g.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the cases as Ray tasks: without ADDRESS on a Ray started on this machine (or "
                        "RAY_ADDRESS), 'auto' for the cluster this machine belongs to, HOST:PORT of a head "
                        "node, or ray://HOST:10001 (Ray Client). Implied by several cases, a glob or a list file")
    g.add_argument("--retries", type=int, default=defaults.retries, metavar="N",
                   help=f"attempts after a case fails, and after a worker dies under it (default {defaults.retries})")
    g.add_argument("--cpus-per-case", type=float, default=defaults.cpus_per_case, metavar="N",
                   help=f"CPUs each case reserves; torch and OpenCV use as many threads (default {defaults.cpus_per_case:g})")
    g.add_argument("--gpus-per-case", type=float, default=None, metavar="N",
                   help="GPUs each case reserves, fractions share one (default 1 when the cluster has GPUs "
                        "and --device is not cpu, else 0)")
    g.add_argument("--num-cpus", type=int, default=None, metavar="N",
                   help="CPUs of a Ray started here (default: all of this machine's)")
    parser.epilog = (parser.epilog or "") + EPILOG


def wanted(args: argparse.Namespace) -> bool:
    """Whether the command line asks for a batch rather than one case."""
    return len(args.video_dir) > 1 or args.ray is not None or is_batch_spec(args.video_dir[0])


def run(args: argparse.Namespace, overrides: dict) -> int:
    """Run the batch; exit code 0 when every case is complete, 1 when some failed."""
    if args.out is None:
        raise CliError("a batch needs --out OUT: each case goes to OUT/<case name>/, the summary to OUT/batch.json")
    options = BatchOptions(address=args.ray or None, num_cpus=args.num_cpus, cpus_per_case=args.cpus_per_case,
                           gpus_per_case=args.gpus_per_case, retries=args.retries, progress=vars(args).get("progress", True))
    summary = run_batch(args.video_dir, args.out, overrides, options)
    totals = summary.totals
    print(f"{totals['complete']}/{totals['cases']} cases complete ({totals['already_complete']} already before), "
          f"{totals['failed']} failed -> {summary.path}")
    if totals["frames_this_run"]:
        print(f"  {totals['frames_this_run']} frames in {totals['wall_s']:.1f} s over the cluster "
              f"({totals['frames_per_s']:.2f} frames/s)")
    for case in summary.failed:
        print(f"  {case.status} {case.name}: {case.error}" + (f" ({case.not_retried})" if case.not_retried else ""))
    return 1 if summary.failed else 0
