"""Instruments that work: a cycle of enter, sweep, grasp and retract, pivoting about the trocar.

Each cycled instrument keeps its tool (shaft, clevis, jaws, trocar) and moves its jaw tip:

- **enter** (0.3-0.6 s): inserted along its shaft from outside the view to above the tissue;
- **sweep** (0.5-0.9 s): the tip travels 8-14 mm in front of the tissue (along the view)
  across 30-70 % of the half view, the shaft pivoting about the trocar, the jaws opening;
- **grasp** (0.6-1.0 s): it moves in along its shaft onto the tissue until it dents it by 2-4 mm
  (see :mod:`endostereo.synth.deformation`), the jaws close, it holds;
- **retract** (0.3-0.6 s): pulled back out along the shaft until it has left the view;
- **out** (0.4-1.2 s), then the cycle repeats.

The first instrument starts entering at t = 0, any other one 0.2-1.0 s later. The jaws open
sideways (their opening plane kept perpendicular to the view direction), so the two jaws reach
the tissue together.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from endostereo.synth.deformation import Push
from endostereo.synth.instruments import Instrument, _unit
from endostereo.synth.meshes import Mesh


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class CycledInstrument:
    """An instrument moving through the work cycle (positions world frame, mm; times s).

    Attributes:
        tool: the instrument's geometry and trocar (its own wobble is not used).
        start_s: when the first cycle starts; before it the instrument waits out of view.
        phases_s: (5,) durations of enter, sweep, grasp, retract and out.
        path_mm: K x 3 jaw-tip positions of the sweep; the last hovers above the grasp site.
        grasp_mm: (3,) jaw-tip position while grasping.
        enter_from_mm, retract_to_mm: (3,) jaw-tip positions out of view where the cycle starts
            and ends (on the shaft's line through the first and the grasp tip position).
        open_rad: jaw opening during the sweep.
    """

    tool: Instrument
    start_s: float
    phases_s: np.ndarray
    path_mm: np.ndarray
    grasp_mm: np.ndarray
    enter_from_mm: np.ndarray
    retract_to_mm: np.ndarray
    open_rad: float

    @property
    def period_s(self) -> float:
        return float(np.sum(self.phases_s))

    def tip_at(self, time_s: float) -> tuple[np.ndarray, float, str]:
        """(jaw-tip position (3,), jaw opening rad, phase name) at ``time_s``."""
        if time_s < self.start_s:
            return self.enter_from_mm, 0.0, "out"
        u = (time_s - self.start_s) % self.period_s
        enter, sweep, grasp, retract, _ = self.phases_s
        if u < enter:
            s = _smoothstep(u / enter)
            return (1 - s) * self.enter_from_mm + s * self.path_mm[0], 0.0, "enter"
        u -= enter
        if u < sweep:
            s = _smoothstep(u / sweep) * (len(self.path_mm) - 1)
            k = min(int(s), len(self.path_mm) - 2)
            tip = self.path_mm[k] + (s - k) * (self.path_mm[k + 1] - self.path_mm[k])
            return tip, self.open_rad * _smoothstep((u / sweep - 0.3) / 0.5), "sweep"
        u -= sweep
        if u < grasp:
            g = u / grasp
            s = _smoothstep(g / 0.45)
            tip = (1 - s) * self.path_mm[-1] + s * self.grasp_mm
            return tip, self.open_rad * (1.0 - _smoothstep((g - 0.45) / 0.3)), "grasp"
        u -= grasp
        if u < retract:
            s = _smoothstep(u / retract)
            return (1 - s) * self.grasp_mm + s * self.retract_to_mm, 0.0, "retract"
        return self.retract_to_mm, 0.0, "out"

    def hinge_at(self, time_s: float) -> np.ndarray:
        """(3,) jaw hinge: on the line from the trocar through the tip, a jaw length behind it."""
        return self._hinge(self.tip_at(time_s)[0])

    def _hinge(self, tip: np.ndarray) -> np.ndarray:
        return tip + self.tool.jaw_length_mm * _unit(self.tool.fulcrum_mm - tip)

    def _pose(self, time_s: float) -> tuple[np.ndarray, float, float]:
        tip, opening, _ = self.tip_at(time_s)
        hinge = self._hinge(tip)
        return hinge, opening, sideways_roll(self.tool, hinge)

    def mesh(self, time_s: float) -> Mesh:
        """The instrument at ``time_s`` in the world frame."""
        return self.tool.mesh_at(*self._pose(time_s))

    def contact_points(self, time_s: float) -> np.ndarray:
        """Points on its front at ``time_s`` (see :meth:`Instrument.contact_points_at`)."""
        return self.tool.contact_points_at(*self._pose(time_s))


def sideways_roll(tool: Instrument, hinge: np.ndarray) -> float:
    """The roll that keeps the jaws' opening direction perpendicular to the view (+z)."""
    back = _unit(tool.fulcrum_mm - hinge)
    e1 = _unit(np.cross(back, [0.0, 1.0, 0.0]))
    e2 = np.cross(back, e1)
    # The opening direction is -sin(roll) e1 + cos(roll) e2: zero z component.
    return float(np.arctan2(e2[2], e1[2]))


class _RestSurface:
    """Ray queries against the tissue at rest, to plan the cycle."""

    def __init__(self, tissue: Mesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3c.Tensor(tissue.vertices), o3c.Tensor(tissue.triangles.astype(np.uint32)))

    def first_hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        rays = np.c_[np.broadcast_to(origin, dirs.shape), dirs].astype(np.float32)
        return self.scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()

    def below_z(self, points: np.ndarray) -> np.ndarray:
        """Depth of the first tissue along +z from 30 mm in front of each point (inf: none)."""
        origin = points - [0.0, 0.0, 30.0]
        rays = np.c_[origin, np.tile([0.0, 0.0, 1.0], (len(points), 1))].astype(np.float32)
        return origin[:, 2] + self.scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()


def _in_view(points: np.ndarray, half_fov: np.ndarray, margin: float) -> np.ndarray:
    z = points[..., 2]
    return (z > 1.0) & np.all(np.abs(points[..., :2]) < margin * half_fov * np.maximum(z, 1.0)[..., None], axis=-1)


def _exit_distance(tip: np.ndarray, fulcrum: np.ndarray, half_fov: np.ndarray, jaw_length_mm: float) -> float:
    """How far to pull the tip back along the shaft until it is well out of the view (with a
    margin for camera motion and the jaws' width), the hinge staying short of the trocar."""
    direction = _unit(fulcrum - tip)
    length = float(np.linalg.norm(fulcrum - tip))
    s = np.arange(0.0, length, 1.0)
    inside = _in_view(tip + s[:, None] * direction, half_fov, 1.4)
    last = s[np.flatnonzero(inside)[-1]] if inside.any() else 0.0
    return float(min(last + 15.0, length - jaw_length_mm - 3.0))


def _shaft_clear(surface: _RestSurface, tip: np.ndarray, fulcrum: np.ndarray, half_fov: np.ndarray,
                 skip_mm: float, tool_radius_mm: float) -> bool:
    """The shaft line from ``skip_mm`` behind the tip until it leaves the view meets no tissue,
    and passes at least 12 mm from the scope."""
    direction = _unit(fulcrum - tip)
    reach = _exit_distance(tip, fulcrum, half_fov, 0.0)
    # The line of the shaft's underside (its radius towards the tissue, +z).
    start = tip + skip_mm * direction + [0.0, 0.0, tool_radius_mm]
    t = surface.first_hit(start, direction[None])[0]
    to_origin = -start - np.dot(-start, direction) * direction
    return bool(t > reach - skip_mm) and float(np.linalg.norm(to_origin)) > 12.0


def _tip_above(surface: _RestSurface, direction: np.ndarray, fulcrum: np.ndarray, height_mm: float) -> np.ndarray | None:
    """Jaw tip on the shaft's line through the tissue the view ray ``direction`` sees, ``height_mm``
    in front of it along the view (at most 40 mm back along the shaft)."""
    t = surface.first_hit(np.zeros(3), direction[None])[0]
    if not np.isfinite(t):
        return None
    site = t * direction
    back = _unit(fulcrum - site)
    return site + min(height_mm / max(-back[2], 0.25), 40.0) * back


def _tool_free(surface: _RestSurface, tool: Instrument, tip: np.ndarray, opening: float) -> bool:
    """The tool with its jaw tip at ``tip`` stays at least 1 mm in front of the tissue at rest
    (breathing only moves the tissue away), and the tip is in sight of the scope."""
    hinge = tip + tool.jaw_length_mm * _unit(tool.fulcrum_mm - tip)
    points = tool.contact_points_at(hinge, opening, sideways_roll(tool, hinge))
    gap = surface.below_z(points) - points[:, 2]
    # The ray to the tip (direction = the tip, so t = 1 at the tip) meets no tissue before it.
    seen = surface.first_hit(np.zeros(3), tip[None])[0] > 1.0
    return bool(np.all(~np.isfinite(gap) | (gap > 1.0))) and bool(seen)


def _grasp_tip(surface: _RestSurface, tool: Instrument, hover: np.ndarray, push_mm: float) -> np.ndarray:
    """The tip on the shaft line through ``hover`` where the closed jaws reach ``push_mm`` past
    the rest surface (the push the tissue gets)."""
    inward = _unit(hover - tool.fulcrum_mm)
    along = 0.0
    for _ in range(6):
        tip = hover + along * inward
        hinge = tip + tool.jaw_length_mm * (-inward)
        points = tool.contact_points_at(hinge, 0.0, sideways_roll(tool, hinge))
        # The push the tissue gets is the depth past the rest surface plus the clearance; points
        # deeper than the push model's limit are behind tissue, not on it (they do not push).
        need = points[:, 2] + Push().clearance_mm - surface.below_z(points)
        deepest = float(np.max(need[np.isfinite(need) & (need > -20.0) & (need < Push().max_mm)], initial=-20.0))
        along += (push_mm - deepest) / max(inward[2], 0.2)
    return hover + along * inward


def cycle_instrument(rng: np.random.Generator, tool: Instrument, tissue: Mesh, half_fov: np.ndarray,
                     start_s: float) -> CycledInstrument:
    """Plan a work cycle for ``tool`` over ``tissue`` (at rest) seen with ``half_fov`` (2,)."""
    surface = _RestSurface(tissue)
    fulcrum = tool.fulcrum_mm
    phases = np.array([rng.uniform(0.3, 0.6), rng.uniform(0.5, 0.9), rng.uniform(0.6, 1.0),
                       rng.uniform(0.3, 0.6), rng.uniform(0.4, 1.2)])
    height = float(rng.uniform(8.0, 14.0))
    push_mm = float(rng.uniform(2.0, 4.0))
    best, best_score = None, -1.0
    for _ in range(40):
        site = rng.uniform(-0.45, 0.45, 2)
        angle = rng.uniform(0, 2 * np.pi)
        start = np.clip(site + rng.uniform(0.3, 0.7) * np.array([np.cos(angle), np.sin(angle)]), -0.6, 0.6)
        bend = rng.uniform(-0.15, 0.15)
        s = np.linspace(0.0, 1.0, 12)[:, None]
        normal = np.array([-(site - start)[1], (site - start)[0]])
        xy = (start + s * (site - start) + bend * np.sin(np.pi * s) * normal) * half_fov
        tips = [_tip_above(surface, np.array([x, y, 1.0]), fulcrum, height) for x, y in xy]
        if any(t is None for t in tips):
            continue
        path = np.stack(tips)
        opening = float(max(tool.open_max_rad, 0.5))
        clear = [_shaft_clear(surface, t, fulcrum, half_fov, 0.0, tool.radius_mm)
                 and _tool_free(surface, tool, t, opening) for t in path]
        grasp = _grasp_tip(surface, tool, path[-1], push_mm)
        clear.append(_shaft_clear(surface, grasp, fulcrum, half_fov, tool.jaw_length_mm + 6.0, tool.radius_mm))
        score = float(np.mean(clear)) + (1.0 if clear[-1] else 0.0)
        if score > best_score:
            best, best_score = (path, grasp), score
        if all(clear):
            break
    if best is None:  # the view never sees tissue: hover where the tool was meant to
        path, grasp = np.stack([tool.target_mm, tool.target_mm]), tool.target_mm
    else:
        path, grasp = best
    jaw = tool.jaw_length_mm
    enter_from = path[0] + _exit_distance(path[0], fulcrum, half_fov, jaw) * _unit(fulcrum - path[0])
    retract_to = grasp + _exit_distance(grasp, fulcrum, half_fov, jaw) * _unit(fulcrum - grasp)
    return CycledInstrument(tool, float(start_s), phases, path, grasp, enter_from, retract_to,
                            float(max(tool.open_max_rad, 0.5)))
