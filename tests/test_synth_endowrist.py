"""EndoWrist-like instruments in synthetic scenes: their geometry (wrist bend, jaw tip), their
rendered mask and look, and the instrument style choice (the default renders exactly as before)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from endostereo.errors import InputError
from endostereo.synth.endowrist import EndoWrist, sample_endowrist
from endostereo.synth.materials import INSTRUMENT_MATERIALS, PLASTIC_DARK, POLISHED, SLEEVE
from endostereo.synth.render import StereoRenderer
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.sensor import Effects
from endostereo.synth.world import build_world

SIZE = (160, 128)


def _tool(**changes) -> EndoWrist:
    """A tool 45 mm in front of the camera, its trocar off to the upper right."""
    base = sample_endowrist(np.random.default_rng(1), np.array([0.0, 0.0, 45.0]), 80.0, inserted=True)
    values = dict(fulcrum_mm=np.array([120.0, -90.0, 20.0]), target_mm=np.array([0.0, 0.0, 45.0]),
                  wobble_mm=np.zeros(2), radius_mm=3.5, jaw_length_mm=10.0, wrist_mm=6.0, bend_rad=0.0,
                  bend_dir_rad=0.3, sleeve_mm=0.0, shaft_material=PLASTIC_DARK, fenestrated=False,
                  marks_mm=np.zeros((0, 4)), smears_mm=np.zeros((0, 4)), bands_mm=np.zeros((0, 2)),
                  bloody_jaw=False)
    values.update(changes)
    return replace(base, **values)


def _render(tool: EndoWrist, seed: int = 4):
    """(image, hits material H x W, instrument truth H x W, world) of ``tool`` alone in a world."""
    world = build_world(seed, SIZE, "static", Effects.ideal(), instruments=0, organs=0, instrument_style="endowrist")
    scene = replace(world.scene, instruments=(tool,))
    renderer = StereoRenderer(scene, world.rig, Effects.ideal(), 1)
    renderer.at(0.0)
    pose = np.eye(4)
    left = renderer.cast("rect_left", pose)
    right = renderer.cast("rect_right", pose)
    from endostereo.synth.truth import stereo_truth

    truth = stereo_truth(world.rig.rect, left, right, renderer.caster)
    image = renderer.image(left, pose, np.random.default_rng(0))[0]
    return image, left.hits.material.reshape(SIZE[1], SIZE[0]), truth.instrument, world


def _pixel(world, point_mm: np.ndarray) -> tuple[int, int]:
    """(x, y) of a raw-left-camera point in the rectified left view: P1 [R1 X; 1]."""
    rect = world.rig.rect
    u = rect.P1 @ np.r_[rect.R1 @ point_mm, 1.0]
    return int(round(u[0] / u[2])), int(round(u[1] / u[2]))


def test_a_straight_tool_has_its_jaw_tip_a_jaw_length_down_the_shaft():
    tool = _tool()
    hinge = tool.hinge_at(0.0)
    back = (tool.fulcrum_mm - hinge) / np.linalg.norm(tool.fulcrum_mm - hinge)
    assert np.allclose(tool.jaw_tip_at(hinge, 0.0), hinge - 10.0 * back, atol=1e-9)


def test_the_wrist_bend_turns_the_jaws_by_its_angle_about_the_joint():
    tool = _tool(bend_rad=0.7)
    hinge = tool.hinge_at(0.0)
    back = (tool.fulcrum_mm - hinge) / np.linalg.norm(tool.fulcrum_mm - hinge)
    joint = hinge + 6.0 * back
    tip = tool.jaw_tip_at(hinge, 0.0)
    reach = tip - joint
    assert np.linalg.norm(reach) == pytest.approx(16.0, abs=1e-9)  # wrist 6 mm + jaws 10 mm, rigid
    assert np.degrees(np.arccos(np.dot(reach, -back) / 16.0)) == pytest.approx(np.degrees(0.7), abs=1e-6)


def test_the_rendered_mask_covers_the_projected_jaw_tip_of_a_bent_tool():
    tool = _tool(bend_rad=0.8, open_max_rad=0.0)  # closed jaws: the points between them are on both
    _, material, instrument, world = _render(tool)
    hinge = tool.hinge_at(0.0)
    for along in (0.3, 0.8):
        x, y = _pixel(world, tool.jaw_tip_at(hinge, tool.opening_at(0.0), along=along))
        assert 0 <= x < SIZE[0] and 0 <= y < SIZE[1]
        assert instrument[y, x] and material[y, x] == POLISHED
    # The tool is in the mask, and only the tool: the tissue is not.
    assert 0.01 < instrument.mean() < 0.5
    assert np.array_equal(instrument, np.isin(material, INSTRUMENT_MATERIALS))


def test_a_black_matte_shaft_renders_darker_than_its_metal_jaws_and_a_sleeve_brighter():
    image, material, _, _ = _render(_tool(sleeve_mm=8.0))
    luma = image.astype(float).mean(axis=2)
    shaft, jaws, sleeve = (luma[material == m] for m in (PLASTIC_DARK, POLISHED, SLEEVE))
    assert len(shaft) > 20 and len(jaws) > 5 and len(sleeve) > 5
    assert np.median(shaft) < 0.6 * np.median(jaws)
    assert np.median(sleeve) > np.median(shaft) + 40


def test_the_default_style_renders_what_an_explicit_grasper_style_renders(tmp_path):
    a = write_recording(tmp_path / "default", SynthConfig(size=SIZE, frames=2, seed=3, layout="images"), progress=False)
    b = write_recording(tmp_path / "grasper", SynthConfig(size=SIZE, frames=2, seed=3, layout="images",
                                                          instrument_style="grasper"), progress=False)
    files = sorted(p.relative_to(a.out_dir) for p in a.out_dir.rglob("*") if p.is_file())
    assert len(files) > 10
    for name in files:
        assert (a.out_dir / name).read_bytes() == (b.out_dir / name).read_bytes(), name
    c = write_recording(tmp_path / "mixed", SynthConfig(size=SIZE, frames=2, seed=3, layout="images",
                                                        instrument_style="endowrist", instruments=2), progress=False)
    assert (c.out_dir / "left" / "000000.png").read_bytes() != (a.out_dir / "left" / "000000.png").read_bytes()
    assert "instrument_style: endowrist" in (c.out_dir / "endostereo.yaml").read_text()
    assert "instrument_style" not in (a.out_dir / "endostereo.yaml").read_text()


def test_a_grasper_world_draws_the_same_tools_and_materials_as_the_default():
    for seed in (0, 7):
        default = build_world(seed, SIZE, instrument_motion=True)
        grasper = build_world(seed, SIZE, instrument_motion=True, instrument_style="grasper")
        assert np.array_equal(default.scene.materials.albedo, grasper.scene.materials.albedo)
        assert len(default.scene.materials.albedo) == 4
        a, b = default.scene.instruments_mesh(1.0), grasper.scene.instruments_mesh(1.0)
        assert (a is None) == (b is None) and (a is None or np.array_equal(a.vertices, b.vertices))


def test_bad_styles_are_refused_naming_the_flag():
    with pytest.raises(InputError, match="--instrument-style 'pliers'"):
        SynthConfig(instrument_style="pliers")
    with pytest.raises(InputError, match="needs --family default"):
        SynthConfig(instrument_style="mixed", family="heldout")


def test_working_endowrist_tools_render_in_moving_scenes():
    world = build_world((5, 1), SIZE, instrument_motion=True, instruments=2, instrument_style="mixed")
    seen = 0
    for t in (0.5, 1.5, 2.5, 3.5):
        world.renderer.at(t)
        hits = world.renderer.cast("rect_left", world.poses(np.array([t]))[0])
        seen += int(np.isin(hits.hits.material, INSTRUMENT_MATERIALS).any())
    assert seen >= 1
