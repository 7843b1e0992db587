"""``OutputSettings``: what a run writes beside its depth maps and mesh (flags of the "outputs" group)."""
from __future__ import annotations

from dataclasses import dataclass

from endostereo.options import flag_of, option, require

DEPTH_FRAMES = ("rectified", "raw")
RERUN_MODES = ("save", "spawn", "connect", "off")


@dataclass(frozen=True)
class OutputSettings:
    """Extra depth maps, the Rerun recording and how often live sinks get the mesh so far."""

    depth_frame: str = option("rectified", "--depth-frame", choices=DEPTH_FRAMES,
                              help="raw: also write depth_raw/ in the raw left image (SCARED's ground-truth view)")
    rerun: str = option("save", "--rerun", metavar="MODE",
                        help="save (OUT/recording.rrd), spawn (a viewer), connect[=URL], or off")
    partial_mesh_every: int = option(30, "--mesh-every", type=int, metavar="N",
                                     help="send the mesh so far to Rerun every N frames, 0 never")

    def relevant(self) -> dict:
        """The fields that decide what is written to OUT's depth folders."""
        return {"depth_frame": self.depth_frame}

    def validate(self) -> None:
        """Raise InputError, naming the flag, for a value no run can use."""
        require(self.depth_frame in DEPTH_FRAMES,
                f"{flag_of(self, 'depth_frame')} must be rectified or raw, got {self.depth_frame!r}")
        require(self.rerun.split("=", 1)[0] in RERUN_MODES,
                f"{flag_of(self, 'rerun')} must be save, spawn, connect[=URL] or off, got {self.rerun!r}")
        require(self.partial_mesh_every >= 0,
                f"{flag_of(self, 'partial_mesh_every')} must be >= 0, got {self.partial_mesh_every}")
