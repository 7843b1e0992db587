"""The instrument segmenter on real da Vinci frames, against instrument outlines drawn by hand.

    python3 benchmarks/instruments_real.py FRAMES_DIR [--right-frames DIR]
        [--labels benchmarks/instruments_real_labels.json] [--segmenter default|FILE]
        [--segmenter-prior none|saturation|saturation+regions|depth|saturation+regions+depth]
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
parameters chosen on the tuning half over PRIOR_GRID (the colour prior over COLOUR_GRID; the best
pooled IoU, and the best among those masking at most MAX_TISSUE_WRONG of its tissue), and the
defaults, are scored on the tuning half, the
held-out half (the honest figure) and all frames. ``--segmenter-prior`` sets the prior of the
per-frame table (default: the segmenter's, DEFAULT_PRIOR).

``--right-frames DIR`` (the right views, ``Offline/frame_decenti/frame/right/``; a frame pairs with the
file of the same name, or with STEM_r.jpg as the repository names one of them) adds the depth priors
(DEPTH_PRIORS), tuned over DEPTH_GRID by the same rules. Each pair is matched by SGBM as stored: the
repository's calibration (``CalibrationParameters.xml``, for the 1920 x 1080 frames these are cut from)
puts matching features 3.2 px apart vertically (median) where the stored pair has them 1.7 px apart, so
it is not used; SGBM matches the pair at half size (SGBM_SCALE), where the rows are 0.85 px apart, and
its disparity is brought back to the frame's size and pixels. The principal points of the two views
differ by about 97 px, so disparities are negative on far tissue; the depth priors use differences only.
The result then keeps only what depth adds (:func:`result_figures`): the rest is the run without it.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError
from endostereo.instruments.depth_prior import relative_disparity
from endostereo.instruments.priors import (ALL_PRIORS, COLOUR_PRIORS, DEFAULT_PRIOR, DEPTH_PRIORS, IMAGE_PART, PRIORS,
                                           PriorParameters, apply_prior, border_regions, default_parameters, depth_step,
                                           image_prior, saturation)
from endostereo.instruments.real_labels import (DEFAULT_LABELS, find_frames, load_labels, rasterise,  # noqa: F401
                                                tuning_half)
from endostereo.instruments.view import field_stop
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


def prior_masks(saturation: np.ndarray, segmented: np.ndarray, threshold: int) -> dict[str, np.ndarray]:
    """Every measured mask of a frame at one saturation ``threshold``, by row name."""
    low = saturation < threshold
    border = border_regions(low)
    touched = border_regions(border, touching=segmented)
    return {"saturation < t": low, "saturation < t, border regions": border,
            "segmenter restricted to L": segmented & border, "segmenter grown by the regions of L it touches":
            segmented | touched, "regions of L the segmenter touches": touched}


#: An instrument part (8-connected region of a frame's labels) counts in :func:`saturation_split`
#: when it covers at least this share of the frame: a sliver's median is its edge's.
MIN_PART_SHARE = 0.001


def saturation_split(frames: list[dict]) -> dict[str, int]:
    """Where labelled instruments and tissue part in HSV saturation (0-255) on ``frames``: the
    largest median saturation of an instrument part (:data:`MIN_PART_SHARE`), the smallest median
    saturation of a frame's tissue (ignore regions left out), and their midpoint (each frame: its
    "saturation", "truth" and "ignore" maps), the threshold of
    the priors' tissue rule (``PriorParameters.tissue_saturation_min``)."""
    part_max, tissue_min = 0, 255
    for frame in frames:
        sat = frame["saturation"]
        count, labels = cv2.connectedComponents(frame["truth"].astype(np.uint8), connectivity=8)
        for k in range(1, count):
            part = labels == k
            if part.mean() >= MIN_PART_SHARE:
                part_max = max(part_max, int(np.median(sat[part])))
        tissue_min = min(tissue_min, int(np.median(sat[~frame["truth"] & ~frame["ignore"]])))
    return {"instrument parts, largest median": part_max, "tissue, smallest median": tissue_min,
            "midpoint": (part_max + tissue_min) // 2}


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
    """The segmenter's mask of ``frame`` ({"probability", "rgb", "disparity" (depth priors), ...}) with
    ``prior``: the prior, then the border rule, as :meth:`InstrumentSegmenter.segment` does."""
    stop = frame.get("stop")
    return border_regions(apply_prior(prior, frame["probability"], frame["rgb"], threshold, params,
                                      disparity_px=frame.get("disparity"), stop=stop), stop=stop)


#: Most tissue a prior's parameters may mask on the tuning half for the constrained choice (the
#: defaults of PriorParameters are that choice).
MAX_TISSUE_WRONG = 0.02


def tune_segmenter_priors(frames: list[dict], max_tissue_wrong: float | None = None) -> dict[str, PriorParameters]:
    """Per prior of PRIORS, the parameters of PRIOR_GRID with the best IoU pooled over ``frames``
    (with ``max_tissue_wrong``: among those masking at most that share of their tissue; the best IoU
    when none does)."""
    best: dict[str, PriorParameters] = {"none": PriorParameters()}
    for prior in PRIORS[1:]:
        keys = parameter_keys(prior)
        grid = COLOUR_GRID if prior in COLOUR_PRIORS else PRIOR_GRID
        scored = []
        for values in itertools.product(*(grid[k] for k in keys)):
            params = PriorParameters(**dict(zip(keys, values)))
            total = sum((score(segmenter_mask(f, prior, params), f["truth"], f["ignore"]) for f in frames), Counts())
            scored.append((total, params))
        best[prior] = _best(scored, max_tissue_wrong)
    return best


def _best(scored: list[tuple[Counts, PriorParameters]], max_tissue_wrong: float | None) -> PriorParameters:
    """The parameters with the best pooled IoU among those masking at most ``max_tissue_wrong`` of
    the tissue (None: no limit); the best IoU of all when none keeps to it."""
    allowed = [item for item in scored if (item[0].tissue_wrong or 0.0) <= (max_tissue_wrong or 1.0)] or scored
    return max(allowed, key=lambda item: item[0].iou or 0.0)[1]


#: The colour prior's own parameters (PriorParameters fields).
COLOUR_KEYS = ("colour_seed_saturation_max", "colour_tissue_saturation_min")
#: The grid the colour prior is tuned over: its saturation part on fewer values than PRIOR_GRID
#: (each is tried with every colour setting: GrabCut takes about 0.1 s a frame), its own in full.
COLOUR_GRID = {"unsure_probability": (0.05, 0.3), "saturation_max": (64, 128), "region_saturation_max": (32, 48),
               "colour_seed_saturation_max": (32, 40, 48, 56), "colour_tissue_saturation_min": (64, 80, 96)}
#: The depth priors' own parameters (PriorParameters fields).
DEPTH_KEYS = ("near_disparity_px", "near_saturation_max", "tissue_window", "tissue_percentile")
#: The grid the depth priors are tuned over: the saturation part of ``saturation+regions+depth`` on
#: fewer values than PRIOR_GRID (each is tried with every depth setting), the depth part in full.
DEPTH_GRID = {"unsure_probability": (0.02, 0.05, 0.3), "saturation_max": (64, 128),
              "region_saturation_max": (32, 48, 64), "near_disparity_px": (15, 20, 25, 30),
              "near_saturation_max": (0, 48, 64, 96), "tissue_window": (0.25, 0.5), "tissue_percentile": (10, 25)}


def parameter_keys(prior: str) -> tuple[str, ...]:
    """The PriorParameters fields ``prior`` uses."""
    image = {"none": (), "saturation": ("unsure_probability", "saturation_max"),
             "saturation+regions": ("unsure_probability", "saturation_max", "region_saturation_max")}
    if prior in image:
        return image[prior]
    if prior in COLOUR_PRIORS:
        return image[IMAGE_PART[prior]] + COLOUR_KEYS
    return image[IMAGE_PART[prior]] + DEPTH_KEYS


def _relative(frame: dict, params: PriorParameters) -> np.ndarray:
    """The frame's relative disparity for ``params``' tissue window and percentile, kept in the frame."""
    key = (params.tissue_window, params.tissue_percentile)
    cache = frame.setdefault("relative", {})
    if key not in cache:
        cache[key] = relative_disparity(frame["disparity"], *key)
    return cache[key]


def _depth_choice(frames: list[dict], prior: str, max_tissue_wrong: float | None) -> PriorParameters:
    """The parameters of DEPTH_GRID for depth prior ``prior`` by the rule of :func:`tune_segmenter_priors`.
    Each image-part mask and relative disparity is computed once: the grid is large."""
    image_keys = parameter_keys(IMAGE_PART[prior])
    scored = []
    for image_values in itertools.product(*(DEPTH_GRID[k] for k in image_keys)):
        base = PriorParameters(**dict(zip(image_keys, image_values)))
        masks = [image_prior(IMAGE_PART[prior], f["probability"], f["saturation"], 0.5, base, f.get("stop"))
                 for f in frames]
        for depth_values in itertools.product(*(DEPTH_GRID[k] for k in DEPTH_KEYS)):
            params = replace(base, **dict(zip(DEPTH_KEYS, depth_values)))
            total = sum((score(border_regions(depth_step(m, _relative(f, params), f["saturation"], params, f.get("stop")),
                                              stop=f.get("stop")), f["truth"], f["ignore"])
                         for f, m in zip(frames, masks)), Counts())
            scored.append((total, params))
    return _best(scored, max_tissue_wrong)


def tune_depth_priors(frames: list[dict], max_tissue_wrong: float | None = None) -> dict[str, PriorParameters]:
    """Per prior of DEPTH_PRIORS, the parameters of DEPTH_GRID with the best IoU pooled over ``frames``
    (each with "disparity" and "saturation"), as :func:`tune_segmenter_priors` chooses."""
    return {prior: _depth_choice(frames, prior, max_tissue_wrong) for prior in DEPTH_PRIORS}


#: SGBM matches each pair at this fraction of its size: the stored rows are 1.7 px apart at full size.
SGBM_SCALE = 0.5
#: Disparities SGBM searches, px of the full-size frames: far tissue lies at about -70 px, the nearest
#: instruments at up to about +130 px (feature matches of the 30 pairs).
SGBM_DISPARITIES_PX = (-96, 254)


def right_frame(folder: Path, name: str) -> Path | None:
    """The right view of left frame ``name`` in ``folder``: the same name, or STEM_r with its suffix."""
    for candidate in (Path(folder) / name, Path(folder) / f"{Path(name).stem}_r{Path(name).suffix}"):
        if candidate.is_file():
            return candidate
    return None


def pair_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray) -> np.ndarray:
    """H x W float32 disparity of the left frame, px of the frame (NaN where SGBM has none or its
    left-right check fails), matched at SGBM_SCALE and brought back to the frame's size."""
    from endostereo.matching.sgbm import SgbmMatcher

    h, w = left_rgb.shape[:2]
    small = (int(round(w * SGBM_SCALE)), int(round(h * SGBM_SCALE)))
    pair = [cv2.resize(image, small, interpolation=cv2.INTER_AREA) for image in (left_rgb, right_rgb)]
    low, high = (v * SGBM_SCALE for v in SGBM_DISPARITIES_PX)
    result = SgbmMatcher(min_disparity_px=int(low), num_disparities=int(high - low) + 1).match(*pair)
    disparity = np.where(result.occlusion_prob > 0.5, np.nan, result.disparity_px)
    return cv2.resize(disparity, (w, h), interpolation=cv2.INTER_NEAREST) / SGBM_SCALE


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


def read_disparity(left_rgb: np.ndarray, right_dir: Path, name: str) -> np.ndarray:
    """H x W disparity of left frame ``name`` against its right view in ``right_dir`` (:func:`pair_disparity`)."""
    path = right_frame(right_dir, name)
    if path is None:
        raise InputError(f"{right_dir}: no right view of {name} (looked for {name} and "
                         f"{Path(name).stem}_r{Path(name).suffix})")
    right = read_rgb(path)
    if right.shape != left_rgb.shape:
        raise InputError(f"{path} is {right.shape[1]}x{right.shape[0]} px, its left view "
                         f"{left_rgb.shape[1]}x{left_rgb.shape[0]} px")
    return pair_disparity(left_rgb, right)


def prior_choices(tuning: list[dict], with_depth: bool) -> list[tuple[str, str, PriorParameters]]:
    """(rule, prior, parameters) of every scored choice: no prior, each prior by each rule tuned on
    ``tuning`` (the depth priors too ``with_depth``), and the defaults of DEFAULT_PRIOR and the depth
    priors where no rule chose them."""
    choices = [("-", "none", PriorParameters())]
    constrained = f"best IoU, tissue wrong <= {100 * MAX_TISSUE_WRONG:g} %"
    for rule, limit in (("best IoU", None), (constrained, MAX_TISSUE_WRONG)):
        tuned = {**tune_segmenter_priors(tuning, limit), **(tune_depth_priors(tuning, limit) if with_depth else {})}
        choices += [(rule, prior, tuned[prior]) for prior in ALL_PRIORS[1:] if prior in tuned]
    for prior in (DEFAULT_PRIOR, *(DEPTH_PRIORS if with_depth else ())):
        same = [k for k, (_, p, params) in enumerate(choices) if (p, params) == (prior, default_parameters(prior))]
        if same:
            choices[same[0]] = (f"{choices[same[0]][0]} (the defaults)", *choices[same[0]][1:])
        else:
            choices.append(("the defaults", prior, default_parameters(prior)))
    return choices


def result_figures(frames: dict[str, dict], label: str, total: Counts, per_frame: list[dict], held_rows: list[dict],
                   prior_rows: list[dict], with_depth: bool) -> dict:
    """The figures the result keeps. Without depth: the per-frame mask's IoU per frame and its
    figures pooled over all frames (one line), the held-out table and every prior's choice. With
    depth only what depth adds (the rest repeats the result without it): the default prior's row beside the depth priors' rows, and each frame's IoU
    with ``saturation+regions+depth`` at its defaults."""
    if not with_depth:
        ious = ", ".join(f"{r['frame'].split('.')[0]} {r['IoU']:.2f}" if r["IoU"] is not None else f"{r['frame']} -"
                         for r in per_frame)
        pooled = ", ".join(f"{k} {_fmt(v, percent=k == 'tissue wrong')}" for k, v in total.figures().items())
        return {"held-out half": held_rows, "the segmenter's priors, by half": prior_rows,
                f"{label}, IoU per frame": f"{ious}; all frames pooled: {pooled}"}
    prior = "saturation+regions+depth"
    rows = [r for r in prior_rows if r["prior"] in DEPTH_PRIORS
            or (r["prior"] == DEFAULT_PRIOR and "the defaults" in r["chosen by"])]
    ious = []
    for name, frame in frames.items():
        iou = score(segmenter_mask(frame, prior, default_parameters(prior)), frame["truth"], frame["ignore"]).iou
        ious.append(f"{Path(name).stem} " + ("-" if iou is None else f"{iou:.2f}"))
    return {"the default prior and the depth priors, by half": rows,
            f"{prior} (its defaults), IoU per frame": ", ".join(ious)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frames_dir", type=Path, metavar="FRAMES_DIR")
    ap.add_argument("--labels", type=Path, default=DEFAULT_LABELS)
    ap.add_argument("--segmenter", default="default", metavar="default|FILE")
    ap.add_argument("--prior", default="segmenter", choices=("segmenter", *PRIOR_ROW),
                    help="the mask of the per-frame table and of the picture")
    ap.add_argument("--segmenter-prior", default=None, choices=ALL_PRIORS,
                    help="the segmenter's prior for its unsure pixels (default: the segmenter's default; the depth "
                         "priors need --right-frames)")
    ap.add_argument("--right-frames", type=Path, default=None, metavar="DIR",
                    help="the right views, paired by file name: adds the depth priors")
    ap.add_argument("--picture", type=Path, default=None, metavar="OUT.jpg")
    ap.add_argument("--results-name", default="instruments_real", help="benchmarks/results/NAME.json; '' writes none")
    args = ap.parse_args(argv)
    if args.segmenter_prior in DEPTH_PRIORS and args.right_frames is None:
        raise InputError(f"--segmenter-prior {args.segmenter_prior} needs each frame's disparity: "
                         "give --right-frames")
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
        disparity = None if args.right_frames is None else read_disparity(rgb, args.right_frames, name)
        stop = field_stop(rgb)  # as the segmenter finds it; None on frames without black corners
        frames[name] = {"segmented": segmenter.segment(rgb, disparity), "saturation": saturation(rgb),
                        "rgb": rgb, "probability": probability, "unfiltered": probability > segmenter.threshold,
                        "network": border_regions(probability > segmenter.threshold, stop=stop), "stop": stop,
                        "truth": rasterise(entry["instruments"], size),
                        "ignore": rasterise(entry.get("ignore", []), size),
                        **({} if disparity is None else {"disparity": disparity})}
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
    choices = prior_choices(halves["tuning half"], with_depth=args.right_frames is not None)
    print(f"\nthe segmenter's priors ({segmenter.meta.get('weights')}), parameters chosen on the tuning half")
    print("| prior | chosen by | parameters | frames | IoU | recall | tissue wrong |\n|---|---|---|---|---|---|---|")
    prior_rows = []
    for rule, prior, chosen_params in choices:
        text = ", ".join(f"{k} {getattr(chosen_params, k)}" for k in parameter_keys(prior)) or "-"
        row = {"prior": prior, "chosen by": rule, "parameters": text}
        for half, subset in halves.items():
            counts = sum((score(segmenter_mask(f, prior, chosen_params), f["truth"], f["ignore"]) for f in subset),
                         Counts())
            print(_row(f"{prior} | {rule} | {text} | {half}", counts))
            # One result row per choice: the held-out half in full, the other two by their IoU.
            figures = counts.figures()
            row.update({f"{half}: {k}": v for k, v in figures.items() if half == "held-out half" or k == "IoU"})
        prior_rows.append(row)

    split = saturation_split(halves["tuning half"])
    print("\nsaturation of the tuning half's labels (HSV, 0-255): " + ", ".join(f"{k} {v}" for k, v in split.items())
          + f"; the priors' tissue rule drops masked regions of median {default_parameters(DEFAULT_PRIOR).tissue_saturation_min}"
          " or more")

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

        with_depth = args.right_frames is not None
        path = write_result(args.results_name,
                            result_figures(frames, label, total, per_frame, held_rows, prior_rows, with_depth),
                            about=f"Instrument masks on {len(frames)} real da Vinci frames ({labels.get('source')}) "
                                  "against outlines drawn by hand: the shipped segmenter, and "
                                  + ("the depth priors (SGBM disparity of the stored pairs) beside the default prior, "
                                     if with_depth else "saturation priors ")
                                  + "tuned on half the frames and scored on the other half.",
                            title="Instrument masks on real da Vinci frames"
                                  + (", with stereo depth" if with_depth else ""),
                            split="priors: threshold tuned on half the frames, scored on the held-out half")
        print(f"results: {path}", file=sys.stderr)

if __name__ == "__main__":
    try:
        main()
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
