"""The instrument segmenter on real da Vinci frames, against instrument outlines drawn by hand.

    python3 benchmarks/instruments_real.py FRAMES_DIR [--labels benchmarks/instruments_real_labels.json]
        [--segmenter default|FILE] [--segmenter-prior none|saturation|saturation+regions]
        [--prior segmenter|saturation|segmenter+saturation] [--picture OUT.jpg] [--results-name instruments_real]

FRAMES_DIR holds the frames the labels name: the 1280 x 960 left JPEGs of
github.com/LauraCruciani/DaVinci_project, ``Offline/frame_decenti/frame/left/``, not shipped with
endostereo (docs/instruments.md, "Real da Vinci frames", says how to fetch them). A labelled frame that
is not there is named and skipped.

Each frame goes to the segmenter whole, at its own size, as ``reconstruct`` hands it a rectified left
frame (the segmenter sees every frame 320 px wide). The frames are scored as stored, not rectified, as
the labels are drawn on them. Pixels in a frame's
``ignore`` regions count neither way. Per frame and pooled over all frames' pixels: IoU (labelled and
masked / labelled or masked), recall (share of the labelled pixels masked) and tissue wrong (share of
the other pixels masked).

Two cheap priors, with one threshold t on the HSV saturation (OpenCV's 0-255) chosen for the best
pooled IoU on the tuning half of the frames (sorted by name, every second one from the first), are
scored on the other, held-out half beside the segmenter without a prior (with and without its rule of
keeping only regions that reach the image border); these build on that mask: ``saturation``, saturation < t (metal, black shafts and grey
plastic are far less saturated than tissue), also with the border rule; ``segmenter+saturation``, with
L the regions of saturation < t that reach the border: the segmenter's mask restricted to L, grown by
the regions of L it touches (the ``--prior`` mask), and those regions alone. ``--prior`` picks the mask
of the per-frame table and of ``--picture`` (a row per PICTURE_FRAMES frame: the frame, the mask with
the labelled outline in green, the mask over the frame in blue).

The segmenter's own priors for its unsure pixels (:mod:`endostereo.instruments.priors`), their
parameters chosen on the tuning half over PRIOR_GRID (the best pooled IoU, and the best among those
masking at most MAX_TISSUE_WRONG of its tissue), and the defaults, are scored on the tuning half, the
held-out half (the honest figure) and all frames. ``--segmenter-prior`` sets the prior of the
per-frame table (default: the segmenter's, DEFAULT_PRIOR).
"""
from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError
from endostereo.instruments.priors import DEFAULT_PRIOR, PRIORS, PriorParameters, apply_prior, border_regions
from endostereo.instruments.real_labels import (DEFAULT_LABELS, find_frames, load_labels, rasterise,  # noqa: F401
                                                tuning_half)
from endostereo.io.images import read_rgb

REPO = Path(__file__).resolve().parents[1]
PICTURE_FRAMES = ("021300.jpg", "024500.jpg", "031500.jpg", "094100.jpg")
#: Saturation thresholds the priors are tuned over (OpenCV HSV, 0-255).
THRESHOLDS = tuple(range(16, 256, 8))
#: The mask each ``--prior`` shows (rows of :func:`prior_masks`).
PRIOR_ROW = {"saturation": "saturation < t", "segmenter+saturation": "segmenter grown by the regions of L it touches"}
#: Picture panels, pixels (w, h); three per row.
PANEL = (320, 240)


@dataclass
class Counts:
    """Pixel counts of a mask against labels, over one frame or many."""

    hit: int = 0  # instrument pixels masked
    missed: int = 0  # instrument pixels not masked
    wrong: int = 0  # tissue pixels masked
    tissue: int = 0  # tissue pixels, masked or not

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(self.hit + other.hit, self.missed + other.missed, self.wrong + other.wrong,
                      self.tissue + other.tissue)

    @property
    def iou(self) -> float | None:
        return _share(self.hit, self.hit + self.missed + self.wrong)

    @property
    def recall(self) -> float | None:
        return _share(self.hit, self.hit + self.missed)

    @property
    def tissue_wrong(self) -> float | None:
        return _share(self.wrong, self.tissue)

    def figures(self) -> dict:
        values = {"IoU": self.iou, "recall": self.recall, "tissue wrong": self.tissue_wrong}
        return {k: None if v is None else round(v, 4) for k, v in values.items()}


def _share(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def score(mask: np.ndarray, truth: np.ndarray, ignore: np.ndarray | None = None) -> Counts:
    """Counts of H x W bool ``mask`` against H x W bool ``truth`` (instrument), leaving out ``ignore``."""
    keep = np.ones_like(truth) if ignore is None else ~ignore
    tissue = keep & ~truth
    return Counts(int(np.count_nonzero(mask & truth & keep)), int(np.count_nonzero(~mask & truth & keep)),
                  int(np.count_nonzero(mask & tissue)), int(np.count_nonzero(tissue)))


def low_saturation(image_rgb: np.ndarray) -> np.ndarray:
    """H x W uint8 HSV saturation (0-255) of an H x W x 3 uint8 RGB frame."""
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV)[..., 1]


def prior_masks(saturation: np.ndarray, segmented: np.ndarray, threshold: int) -> dict[str, np.ndarray]:
    """Every measured mask of a frame at one saturation ``threshold``, by row name."""
    low = saturation < threshold
    border = border_regions(low)
    touched = border_regions(border, touching=segmented)
    return {"saturation < t": low, "saturation < t, border regions": border,
            "segmenter restricted to L": segmented & border, "segmenter grown by the regions of L it touches":
            segmented | touched, "regions of L the segmenter touches": touched}


def tune(frames: dict[str, dict]) -> dict[str, int]:
    """Per prior row, the threshold with the best IoU pooled over ``frames`` (name: {"saturation",
    "segmented", "truth", "ignore"})."""
    totals: dict[str, dict[int, Counts]] = {}
    for frame in frames.values():
        for t in THRESHOLDS:
            for row, mask in prior_masks(frame["saturation"], frame["segmented"], t).items():
                by_t = totals.setdefault(row, {})
                by_t[t] = by_t.get(t, Counts()) + score(mask, frame["truth"], frame["ignore"])
    return {row: max(by_t, key=lambda t: by_t[t].iou or 0.0) for row, by_t in totals.items()}


#: The grid the segmenter's priors are tuned over (PriorParameters fields).
PRIOR_GRID = {"unsure_probability": (0.02, 0.05, 0.1, 0.2, 0.3), "saturation_max": (32, 48, 64, 80, 96, 128),
              "region_saturation_max": (32, 48, 64, 80)}


def segmenter_mask(frame: dict, prior: str, params: PriorParameters, threshold: float = 0.5) -> np.ndarray:
    """The segmenter's mask of ``frame`` ({"probability", "rgb", ...}) with ``prior``: the prior,
    then the border rule, as :meth:`InstrumentSegmenter.segment` does."""
    return border_regions(apply_prior(prior, frame["probability"], frame["rgb"], threshold, params))


#: Most tissue a prior's parameters may mask on the tuning half for the constrained choice (the
#: defaults of PriorParameters are that choice).
MAX_TISSUE_WRONG = 0.02


def tune_segmenter_priors(frames: list[dict], max_tissue_wrong: float | None = None) -> dict[str, PriorParameters]:
    """Per prior of PRIORS, the parameters of PRIOR_GRID with the best IoU pooled over ``frames``
    (with ``max_tissue_wrong``: among those masking at most that share of their tissue; the best IoU
    when none does)."""
    best: dict[str, PriorParameters] = {"none": PriorParameters()}
    for prior in PRIORS[1:]:
        keys = [k for k in PRIOR_GRID if prior == "saturation+regions" or k != "region_saturation_max"]
        scored = []
        for values in itertools.product(*(PRIOR_GRID[k] for k in keys)):
            params = PriorParameters(**dict(zip(keys, values)))
            total = sum((score(segmenter_mask(f, prior, params), f["truth"], f["ignore"]) for f in frames), Counts())
            scored.append((total.iou or 0.0, (total.tissue_wrong or 0.0) <= (max_tissue_wrong or 1.0), params))
        allowed = [item for item in scored if item[1]] or scored
        best[prior] = max(allowed, key=lambda item: item[0])[2]
    return best


def _fmt(value: float | None, percent: bool = False) -> str:
    return "-" if value is None else (f"{100 * value:.2f} %" if percent else f"{value:.3f}")


def _row(label: str, c: Counts) -> str:
    return f"| {label} | {_fmt(c.iou)} | {_fmt(c.recall)} | {_fmt(c.tissue_wrong, True)} |"


def picture(rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float | None]], out: Path) -> Path:
    """One row per (name, frame RGB, mask, labelled outline mask, IoU): frame, mask, overlay; JPEG under 300 kB."""
    lines = []
    for name, rgb, mask, truth, iou in rows:
        small = cv2.resize(rgb, PANEL, interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask.astype(np.uint8) * 255, PANEL, interpolation=cv2.INTER_AREA) > 127
        outline = cv2.resize(truth.astype(np.uint8), PANEL, interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(outline, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        panel_mask = np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=2)
        cv2.drawContours(panel_mask, contours, -1, (0, 220, 0), 1)
        overlay = small.copy()
        overlay[m] = (0.45 * overlay[m] + 0.55 * np.array([40, 90, 255])).astype(np.uint8)
        cv2.drawContours(overlay, contours, -1, (0, 220, 0), 1)
        cv2.putText(small, f"{name}  IoU {_fmt(iou)}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        lines.append(np.hstack([small, panel_mask, overlay]))
    bgr = cv2.cvtColor(np.vstack(lines), cv2.COLOR_RGB2BGR)
    out.parent.mkdir(parents=True, exist_ok=True)
    for quality in (85, 75, 65, 55):
        ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok and len(data) < 300_000:
            break
    out.write_bytes(data.tobytes())
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frames_dir", type=Path, metavar="FRAMES_DIR")
    ap.add_argument("--labels", type=Path, default=DEFAULT_LABELS)
    ap.add_argument("--segmenter", default="default", metavar="default|FILE")
    ap.add_argument("--prior", default="segmenter", choices=("segmenter", *PRIOR_ROW),
                    help="the mask of the per-frame table and of the picture")
    ap.add_argument("--segmenter-prior", default=None, choices=PRIORS,
                    help="the segmenter's prior for its unsure pixels (default: the segmenter's default)")
    ap.add_argument("--picture", type=Path, default=None, metavar="OUT.jpg")
    ap.add_argument("--results-name", default="instruments_real", help="benchmarks/results/NAME.json; '' writes none")
    args = ap.parse_args(argv)
    # torch only once the arguments are good
    from endostereo.instruments.segmenter import InstrumentSegmenter

    labels = load_labels(args.labels)
    size = tuple(labels["image_size"])
    present, missing = find_frames(args.frames_dir, sorted(labels["frames"]))
    for name in missing:
        print(f"missing: {args.frames_dir / name} (labelled, not in FRAMES_DIR): skipped", file=sys.stderr)
    if not present:
        raise InputError(f"{args.frames_dir}: none of the {len(missing)} labelled frames is there (fetch "
                         f"{labels.get('source', 'the labelled frames')}, see docs/instruments.md)")
    segmenter = InstrumentSegmenter.load(args.segmenter, prior=args.segmenter_prior or DEFAULT_PRIOR)
    frames: dict[str, dict] = {}
    for name, path in present.items():
        rgb = read_rgb(path)
        if (rgb.shape[1], rgb.shape[0]) != size:
            raise InputError(f"{path} is {rgb.shape[1]}x{rgb.shape[0]} px but {args.labels} labels "
                             f"{size[0]}x{size[1]} px frames")
        entry = labels["frames"][name]
        probability = segmenter.probability(rgb)
        frames[name] = {"segmented": segmenter.segment(rgb), "saturation": low_saturation(rgb), "rgb": rgb,
                        "probability": probability, "unfiltered": probability > segmenter.threshold,
                        "network": border_regions(probability > segmenter.threshold),
                        "truth": rasterise(entry["instruments"], size),
                        "ignore": rasterise(entry.get("ignore", []), size)}
    tuning = tuning_half(list(present))
    # The saturation masks of before the segmenter's priors build on the network's mask alone.
    thresholds = tune({n: {**f, "segmented": f["network"]} for n, f in frames.items() if n in tuning})
    chosen = PRIOR_ROW.get(args.prior)

    def mask_of(frame: dict) -> np.ndarray:
        return frame["segmented"] if chosen is None else prior_masks(
            frame["saturation"], frame["network"], thresholds[chosen])[chosen]

    label = (f"segmenter (prior {segmenter.prior})" if chosen is None
             else f"{chosen} (t = {thresholds[chosen]})")
    print(f"{label} on {len(frames)} real frames ({len(missing)} missing)")
    print("| frame | half | IoU | recall | tissue wrong |\n|---|---|---|---|---|")
    per_frame, total = [], Counts()
    for name, frame in frames.items():
        counts = score(mask_of(frame), frame["truth"], frame["ignore"])
        total += counts
        half = "tuning" if name in tuning else "held out"
        per_frame.append({"frame": name, "half": half, **counts.figures()})
        print(_row(f"{name} | {half}", counts))
    print(_row("all (pooled) | ", total))

    held = [f for n, f in frames.items() if n not in tuning]
    rows = {"segmenter, no prior": sum((score(f["network"], f["truth"], f["ignore"]) for f in held), Counts()),
            "segmenter, no prior, without its border rule": sum(
                (score(f["unfiltered"], f["truth"], f["ignore"]) for f in held), Counts())}
    for row, t in thresholds.items():
        rows[row] = sum((score(prior_masks(f["saturation"], f["network"], t)[row], f["truth"], f["ignore"])
                         for f in held), Counts())
    print(f"\nheld-out half ({len(held)} frames; thresholds t chosen on the other {len(tuning)}; L: regions of "
          "saturation < t that reach the border)")
    print("| mask | t | IoU | recall | tissue wrong |\n|---|---|---|---|---|")
    print(*(_row(f"{row} | {thresholds.get(row, '-')}", counts) for row, counts in rows.items()), sep="\n")
    held_rows = [{"mask": row, "t": thresholds.get(row), **counts.figures()} for row, counts in rows.items()]

    halves = {"tuning half": [f for n, f in frames.items() if n in tuning], "held-out half": held,
              "all frames": list(frames.values())}
    choices = [("-", "none", PriorParameters())]
    for rule, limit in (("best IoU", None), (f"best IoU, tissue wrong <= {100 * MAX_TISSUE_WRONG:g} %", MAX_TISSUE_WRONG)):
        tuned = tune_segmenter_priors(halves["tuning half"], limit)
        choices += [(rule, prior, tuned[prior]) for prior in PRIORS[1:]]
    same = [k for k, (_, prior, params) in enumerate(choices) if (prior, params) == (DEFAULT_PRIOR, PriorParameters())]
    if same:
        choices[same[0]] = (f"{choices[same[0]][0]} (the defaults)", *choices[same[0]][1:])
    else:
        choices.append(("the defaults", DEFAULT_PRIOR, PriorParameters()))
    print(f"\nthe segmenter's priors ({segmenter.meta.get('weights')}), parameters chosen on the tuning half")
    print("| prior | chosen by | parameters | frames | IoU | recall | tissue wrong |\n|---|---|---|---|---|---|---|")
    prior_rows = []
    for rule, prior, chosen_params in choices:
        text = "-" if prior == "none" else ", ".join(
            f"{k} {getattr(chosen_params, k)}" for k in PRIOR_GRID
            if prior == "saturation+regions" or k != "region_saturation_max")
        row = {"prior": prior, "chosen by": rule, "parameters": text}
        for half, subset in halves.items():
            counts = sum((score(segmenter_mask(f, prior, chosen_params), f["truth"], f["ignore"]) for f in subset),
                         Counts())
            print(_row(f"{prior} | {rule} | {text} | {half}", counts))
            # One result row per choice: the held-out half in full, the other two by their IoU.
            figures = counts.figures()
            row.update({f"{half}: {k}": v for k, v in figures.items() if half == "held-out half" or k == "IoU"})
        prior_rows.append(row)

    absent = [n for n in PICTURE_FRAMES if n not in frames]
    if args.picture is not None and absent:
        print(f"no picture: {', '.join(absent)} missing", file=sys.stderr)
    elif args.picture is not None:
        picture([(n, read_rgb(present[n]), mask_of(frames[n]), frames[n]["truth"],
                  score(mask_of(frames[n]), frames[n]["truth"], frames[n]["ignore"]).iou) for n in PICTURE_FRAMES],
                args.picture)
        print(f"picture: {args.picture}", file=sys.stderr)
    if args.results_name:
        from endostereo.benchmarking import write_result

        # The per-frame table is printed; the result keeps each frame's IoU on one line.
        ious = ", ".join(f"{r['frame'].split('.')[0]} {r['IoU']:.2f}" if r["IoU"] is not None else f"{r['frame']} -"
                         for r in per_frame)
        path = write_result(args.results_name, {"all frames, pooled": [{"mask": label, **total.figures()}],
                                                "held-out half": held_rows,
                                                "the segmenter's priors, by half": prior_rows,
                                                f"{label}, IoU per frame": ious},
                            about=f"Instrument masks on {len(frames)} real da Vinci frames ({labels.get('source')}) "
                                  "against outlines drawn by hand: the shipped segmenter, and saturation priors "
                                  "tuned on half the frames and scored on the other half.",
                            title="Instrument masks on real da Vinci frames",
                            split="priors: threshold tuned on half the frames, scored on the held-out half")
        print(f"results: {path}", file=sys.stderr)


if __name__ == "__main__":
    try:
        main()
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
