"""The Rerun sink: streams a reconstruction into a Rerun recording (``recording.rrd``).

This package is the only code of endostereo that imports ``rerun``. It logs what the pipeline hands
it and nothing else; every presentation choice (image compression, map resolution, point
decimation, colours, the layout) is made here.

Scene tree (all lengths in mm; the world frame is the first frame's raw left camera, RDF)::

    world                          ViewCoordinates RDF (static)
    world/camera                   Transform3D world_from_rect, per frame
    world/camera/left              Pinhole (rectified K, RDF), per frame when K changes
    world/camera/left/image        rectified left image (JPEG)
    world/camera/left/dropped      SegmentationImage, 1 where a pixel was dropped (red overlay)
    world/camera/left/disparity    disparity coloured with magma over a fixed range per run (JPEG)
    world/camera/left/depth        DepthImage uint16, 0.1 mm per unit (0 = no depth)
    world/camera/left/occlusion    Image uint8, occlusion probability x 255
    world/camera/left/confidence   Image uint8, confidence x 255
    world/camera/left/rule         SegmentationImage, which rule of sttr+sgbm decided each pixel
                                   (classes named as endostereo.matching.consensus.RULES)
    world/camera/right             Transform3D (baseline along x) + Pinhole, when baseline_mm is known
    world/camera/right/image       rectified right image (JPEG)
    world/points                   Points3D, kept pixels of the frame, coloured, decimated
    world/trajectory               LineStrips3D, camera centres up to the frame
    world/fusion/mesh              Mesh3D, partial meshes while fusing (hidden in the layout)
    world/mesh                     Mesh3D, the fused mesh: static scenes log it once as static data
                                   (visible at every time); dynamic scenes log it on the timeline at
                                   each keyframe and, the model after the last frame, at the last frame
    stats/seconds/<stage>          Scalars, seconds per pipeline stage
    stats/kept_fraction            Scalars, share of pixels kept
    run/settings, run/report       TextDocument (static)
    run/skipped                    TextLog, one warning per frame the pipeline skipped
    (property) review              the sink's presentation choices (:func:`review_hints`)

Timelines: ``frame`` (the frame index) and, when the frame rate is known, ``time`` (the
frame's ``time_s``). The layout (blueprint) is stored in the recording.

Modules: ``layout`` (entity paths, blueprints), ``encode`` (images, maps, points and meshes as
Rerun data), ``sink`` (:class:`RerunSink`), ``recordings`` (:func:`frame_times`, :func:`review_hints`
and :class:`RecordingWriter`, with which review apps write recordings of their own and lay them
out with :func:`compare_blueprint` / :func:`truth_blueprint`).
"""

from endostereo.sinks.rerun.layout import blueprint, compare_blueprint, truth_blueprint
from endostereo.sinks.rerun.recordings import RecordingWriter, frame_times, review_hints
from endostereo.sinks.rerun.sink import MODES, RerunMode, RerunSink

__all__ = ["MODES", "RecordingWriter", "RerunMode", "RerunSink", "blueprint", "compare_blueprint", "frame_times",
           "review_hints", "truth_blueprint"]
