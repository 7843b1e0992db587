"""Entity paths of a run's recording and the layouts (blueprints) that present it."""
from __future__ import annotations

import rerun.blueprint as rrb

#: The application id of every recording endostereo writes (runs and review apps).
APPLICATION_ID = "endostereo"

WORLD = "world"
CAMERA = "world/camera"
LEFT = "world/camera/left"
RIGHT = "world/camera/right"
POINTS = "world/points"
TRAJECTORY = "world/trajectory"
MESH = "world/mesh"
PARTIAL_MESH = "world/fusion/mesh"
STATS = "stats"
RUN = "run"
#: Recording property with the presentation choices of a run (see :func:`review_hints`).
HINTS = "review"
#: Ground truth of synthetic cases (review apps): maps under ``LEFT/truth``, the true surface here.
TRUTH = "truth"
TRUTH_MESH = "world/truth/mesh"
#: Maps drawn in the left camera's image plane that only make sense in 2-D views.
LEFT_MAPS = ("dropped", "instrument", "disparity", "depth", "occlusion", "confidence", "rule")
#: Title of the view of which rule of the consensus (sttr+sgbm) decided each pixel.
RULE_VIEW_TITLE = "rule of sttr+sgbm (hover)"
#: Title of the left image view: the image with what was dropped and where instruments were masked.
LEFT_VIEW_TITLE = "left (red: dropped, blue: instrument)"


def prefix_root(prefix: str) -> str:
    """``/prefix`` (or "" for none): where a run's entity tree starts."""
    return f"/{prefix.strip('/')}" if prefix.strip("/") else ""


def _image_view(name: str, origin: str, *layers: str) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(name=name, origin=origin, contents=[f"$origin/{layer}" for layer in layers])


def _with_panels(layout: rrb.Container) -> rrb.Blueprint:
    """Views take the window; the time panel (scrubbing) stays open."""
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline="frame"),
    )


def _eye(scene_depth_mm: float | None) -> rrb.EyeControls3D | None:
    """Behind, right of and above the first camera (RDF: up is -y), looking at the scene."""
    if scene_depth_mm is None:
        return None
    d = float(scene_depth_mm)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(0.35 * d, -0.45 * d, -0.9 * d),
                             look_target=(0.0, 0.0, d), eye_up=(0.0, -1.0, 0.0))


def scene_view(prefix: str = "", name: str = "3-D scene (mm)", scene_depth_mm: float | None = None,
               hidden: tuple[str, ...] = (PARTIAL_MESH,)) -> rrb.Spatial3DView:
    """The 3-D scene of one run: cameras, points, trajectory, meshes; ``hidden`` start switched off."""
    p = prefix_root(prefix)
    return rrb.Spatial3DView(
        name=name,
        origin=f"{p}/{WORLD}",
        contents=["+ $origin/**", f"- {p}/{LEFT}/{TRUTH}/**"] + [f"- {p}/{LEFT}/{m}" for m in LEFT_MAPS],
        overrides={f"{p}/{entity}": rrb.EntityBehavior(visible=False) for entity in hidden},
        eye_controls=_eye(scene_depth_mm),
    )


def _disparity_title(disparity_max_px: float | None) -> str:
    return "disparity" if disparity_max_px is None else f"disparity (px, 0-{disparity_max_px:g})"


def run_layout(prefix: str = "", scene_depth_mm: float | None = None, disparity_max_px: float | None = None,
               extra_images: tuple[rrb.View, ...] = (), extra_series: tuple[rrb.View, ...] = (),
               hidden: tuple[str, ...] = (PARTIAL_MESH,)) -> rrb.Container:
    """All views of one run (entity paths under ``prefix``), plus ``extra_*`` views of an app."""
    p = prefix_root(prefix)
    left, right = f"{p}/{LEFT}", f"{p}/{RIGHT}"
    images = rrb.Grid(
        _image_view(LEFT_VIEW_TITLE, left, "image", "dropped", "instrument"),
        _image_view("right", right, "image"),
        _image_view(_disparity_title(disparity_max_px), left, "disparity"),
        _image_view("depth (mm)", left, "depth"),
        _image_view("occlusion probability", left, "occlusion"),
        _image_view("confidence", left, "confidence"),
        _image_view(RULE_VIEW_TITLE, left, "image", "rule"),
        *extra_images,
        grid_columns=2,
    )
    series = rrb.Horizontal(
        rrb.TimeSeriesView(name="seconds per stage", origin=f"{p}/{STATS}/seconds"),
        rrb.TimeSeriesView(name="share of pixels kept", origin=f"{p}/{STATS}/kept_fraction"),
        *extra_series,
        rrb.Tabs(
            rrb.TextDocumentView(name="settings", origin=f"{p}/{RUN}/settings"),
            rrb.TextDocumentView(name="report", origin=f"{p}/{RUN}/report"),
            rrb.TextLogView(name="skipped frames", origin=f"{p}/{RUN}/skipped"),
        ),
    )
    return rrb.Vertical(
        rrb.Horizontal(scene_view(prefix, scene_depth_mm=scene_depth_mm, hidden=hidden), images, column_shares=[3, 2]),
        series,
        row_shares=[3, 1],
    )


def blueprint(prefix: str = "", scene_depth_mm: float | None = None,
              disparity_max_px: float | None = None) -> rrb.Blueprint:
    """The review layout of a run: the 3-D scene, the image views side by side, the time series.

    ``prefix`` roots every view at ``prefix/``; ``scene_depth_mm`` places the 3-D eye behind the
    first camera; ``disparity_max_px`` is the top of the disparity colour scale (in its title).
    """
    return _with_panels(run_layout(prefix, scene_depth_mm, disparity_max_px))


def compare_blueprint(prefixes: list[str], labels: list[str],
                      hints: list[dict[str, float]] | None = None) -> rrb.Blueprint:
    """Runs side by side on one timeline: a column per run, and time series that overlay them.

    ``hints`` are the runs' :func:`review_hints` (eye placement, disparity scale), when known.
    """
    columns = []
    for prefix, label, hint in zip(prefixes, labels, hints or [{}] * len(prefixes)):
        left = f"{prefix_root(prefix)}/{LEFT}"
        columns.append(rrb.Vertical(
            scene_view(prefix, name=f"{label}: 3-D scene (mm)", scene_depth_mm=hint.get("scene_depth_mm")),
            rrb.Grid(
                _image_view(f"{label}: {LEFT_VIEW_TITLE}", left, "image", "dropped", "instrument"),
                _image_view(f"{label}: depth (mm)", left, "depth"),
                _image_view(f"{label}: {_disparity_title(hint.get('disparity_max_px'))}", left, "disparity"),
                _image_view(f"{label}: confidence", left, "confidence"),
                grid_columns=2,
            ),
            row_shares=[1, 1],
            name=label,
        ))
    series = rrb.Horizontal(
        rrb.TimeSeriesView(name="share of pixels kept",
                           contents=[f"{prefix_root(p)}/{STATS}/kept_fraction" for p in prefixes]),
        rrb.TimeSeriesView(name="seconds per stage", contents=[f"{prefix_root(p)}/{STATS}/seconds/**" for p in prefixes]),
    )
    return _with_panels(rrb.Vertical(rrb.Horizontal(*columns), series, row_shares=[4, 1]))


def truth_blueprint(scene_depth_mm: float | None, disparity_max_px: float | None,
                    error_max_mm: float) -> rrb.Blueprint:
    """A run's layout plus its ground truth: true depth, the depth error, the drop outcome."""
    images = (
        _image_view("true depth (mm)", f"/{LEFT}", f"{TRUTH}/depth"),
        _image_view(f"|depth error| (mm, 0-{error_max_mm:g})", f"/{LEFT}", f"{TRUTH}/error"),
        _image_view("drop outcome (hover: class)", f"/{LEFT}", "image", f"{TRUTH}/outcome"),
        _image_view("instrument masks vs truth (hover: class)", f"/{LEFT}", "image", f"{TRUTH}/instruments"),
    )
    series = (
        rrb.TimeSeriesView(name="depth error of kept pixels (mm)", origin=f"/{STATS}/{TRUTH}/error_mm"),
        rrb.TimeSeriesView(name="drop decisions (share)", origin=f"/{STATS}/{TRUTH}/drops"),
        rrb.TimeSeriesView(name="instrument mask IoU", origin=f"/{STATS}/{TRUTH}/instrument_iou"),
    )
    return _with_panels(run_layout("", scene_depth_mm, disparity_max_px, images, series,
                                   hidden=(PARTIAL_MESH, TRUTH_MESH)))
