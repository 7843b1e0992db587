"""The settings groups of ``endostereo reconstruct``: one field per option, its flag, the manifest,
the fingerprint a resume compares, and the messages that name the flag."""
from __future__ import annotations

import argparse
import dataclasses
import re

import pytest
import yaml

from endostereo.cli import build_parser
from endostereo.cli._args import add_group, given_settings
from endostereo.errors import InputError
from endostereo.matching import MatchingSettings
from endostereo.options import flag_of, options_of
from endostereo.pipeline.settings import GROUP_OF, GROUPS, ReconstructSettings, changed_settings
from tests.conftest import REPO


def _reconstruct_help() -> str:
    parser = build_parser()
    action = next(a for a in parser._subparsers._group_actions if isinstance(a, argparse._SubParsersAction))
    return action.choices["reconstruct"].format_help()


def test_every_option_has_one_flag_help_and_a_place_in_the_docs():
    text = _reconstruct_help()
    docs = (REPO / "docs" / "reconstruct.md").read_text(encoding="utf-8")
    flags = [f.metadata["flag"] for cls in GROUPS.values() for f in options_of(cls)]
    assert len(flags) == len(set(flags)) == len(GROUP_OF), "every field of every group has its own flag"
    for cls in GROUPS.values():
        for f in options_of(cls):
            assert f.metadata["help"].strip(), f.name
            assert f.metadata["flag"] in text, f"{f.metadata['flag']} is missing from reconstruct --help"
            assert f"`{f.metadata['flag']}" in docs, f"docs/reconstruct.md does not document {f.metadata['flag']}"


def test_flags_parse_into_the_fields_of_their_group():
    parser = argparse.ArgumentParser()
    for name, cls in GROUPS.items():
        add_group(parser, cls, name)
    args = parser.parse_args(["--voxel-size", "1.5", "--depth-range", "30", "120", "--sttr-scales", "0.5,1",
                              "--quiet", "--instrument-margin", "7", "--matcher", "sgbm"])
    given = given_settings(args, *GROUPS.values())
    assert given == {"voxel_size_mm": 1.5, "depth_range_mm": (30.0, 120.0), "sttr_scales": (1.0, 0.5),
                     "progress": False, "instrument_margin_px": 7, "matcher": "sgbm"}
    s = ReconstructSettings.from_values(**given)
    assert s.fusion.voxel_size_mm == 1.5 and s.filtering.depth_range_mm == (30.0, 120.0)
    assert s.matching.sttr_scales == (1.0, 0.5) and s.run.progress is False and s.instruments.instrument_margin_px == 7
    # Flags not given stay out, so the manifest and then the defaults apply.
    assert given_settings(parser.parse_args([]), *GROUPS.values()) == {}
    with pytest.raises(SystemExit):
        parser.parse_args(["--sttr-scales", "2"])


def test_from_values_replace_and_unknown_names():
    s = ReconstructSettings.from_values(matcher="sttr", memory_s=2.0, resume=True)
    assert (s.matching.matcher, s.fusion.memory_s, s.run.resume) == ("sttr", 2.0, True)
    t = s.replace(voxel_size_mm=2.0, matcher="sgbm")
    assert (t.fusion.voxel_size_mm, t.fusion.memory_s, t.matching.matcher) == (2.0, 2.0, "sgbm")
    assert s.matching.matcher == "sttr" and s.fusion.voxel_size_mm == 0.5  # frozen: a copy
    with pytest.raises(TypeError, match="unknown settings voxel_size"):
        ReconstructSettings.from_values(voxel_size=1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.matching.matcher = "sgbm"


def test_the_manifest_fills_the_groups_and_names_a_wrong_key(tmp_path):
    (tmp_path / "endostereo.yaml").write_text(yaml.safe_dump(
        {"fps": 20, "poses": "poses.txt", "reconstruct": {"matcher": "sgbm", "instrument_masks": False,
                                                            "sttr_scales": "0.5, 1", "depth_range_mm": [30, 90]}}))
    s = ReconstructSettings.load(tmp_path, voxel_size_mm=1.0)
    assert s.ingest.fps == 20 and s.matching.matcher == "sgbm" and s.fusion.voxel_size_mm == 1.0
    assert s.fusion.poses == str(tmp_path / "poses.txt")  # relative to the manifest's folder
    assert s.instruments.instrument_masks == "off"  # YAML's bare off is a boolean
    assert s.matching.sttr_scales == (1.0, 0.5) and s.filtering.depth_range_mm == (30.0, 90.0)
    assert ReconstructSettings.load(tmp_path, matcher="sttr").matching.matcher == "sttr"  # flags win
    (tmp_path / "endostereo.yaml").write_text(yaml.safe_dump({"reconstruct": {"voxel_size": 1.0}}))
    with pytest.raises(InputError, match=r"endostereo.yaml: unknown reconstruct settings voxel_size"):
        ReconstructSettings.load(tmp_path)


@pytest.mark.parametrize("values, flag", [
    ({"agreement_px": 0}, "--agreement"), ({"max_roughness_px": -1}, "--max-roughness"),
    ({"max_spread_px": -0.5}, "--max-spread"), ({"max_spread_downscaled_px": -1}, "--max-spread-downscaled"),
    ({"max_spread_near_px": -1}, "--max-spread-near"),
    ({"sttr_refine": -1}, "--sttr-refine"),
    ({"sttr_refine": 1.5}, "--sttr-refine"), ({"sttr_scales": "2"}, "--sttr-scales"),
    ({"matcher": "raft"}, "--matcher"), ({"stride": 0}, "--stride"), ({"min_confidence": 2.0}, "--min-confidence"),
    ({"depth_range_mm": (50, 20)}, "--depth-range"), ({"speckle_size": -1}, "--speckle-size"),
    ({"voxel_size_mm": 0}, "--voxel-size"), ({"voxel_size_mm": 4.0}, "--truncation"), ({"scene": "x"}, "--scene"),
    ({"instrument_margin_px": -1}, "--instrument-margin"), ({"depth_frame": "left"}, "--depth-frame"),
    ({"rerun": "tv"}, "--rerun"), ({"prefetch": 0}, "--prefetch"), ({"every": 0}, "every"),
    ({"resume": True, "overwrite": True}, "--resume and --overwrite"),
])
def test_a_bad_value_is_refused_naming_its_flag(values, flag):
    with pytest.raises(InputError, match=re.escape(flag)):
        ReconstructSettings.from_values(**values).validate()


def test_the_fingerprint_keeps_what_decides_results_by_group():
    default = ReconstructSettings().fingerprint()
    assert set(default) == set(GROUPS) - {"run"}  # run control never decides results
    assert default["matching"]["sttr_scales"] == [1.0, 0.75, 0.5] and default["matching"]["max_spread_px"] == 2.0
    assert default["filtering"]["confidence_threshold"] == 0.2
    assert "end" not in default["ingest"] and "calibration" not in default["ingest"]  # a resume may go further
    assert ReconstructSettings.from_values(matcher="sgbm").fingerprint()["matching"] == {"matcher": "sgbm", "sgbm_block_size": 5}
    sttr = ReconstructSettings.from_values(matcher="sttr", agreement_px=5.0).fingerprint()["matching"]
    assert "agreement_px" not in sttr and sttr["sttr_max_width"] == 1024
    one_size = ReconstructSettings.from_values(sttr_scales=1).fingerprint()["matching"]
    assert "max_spread_px" not in one_size and "max_spread_downscaled_px" not in one_size
    assert ReconstructSettings.from_values(sttr_scales="0.5,1,1").fingerprint() == \
        ReconstructSettings.from_values(sttr_scales=[1, 0.5]).fingerprint()
    off = ReconstructSettings.from_values(instrument_masks="off").fingerprint()["instruments"]
    assert off == {"instrument_masks": "off"}
    assert ReconstructSettings.from_values(resume=True, prefetch=9, device="cpu", rerun="off").fingerprint() == default


def test_changed_settings_name_flags_and_both_values():
    before = ReconstructSettings.from_values(matcher="sgbm").fingerprint()
    now = ReconstructSettings.from_values(voxel_size_mm=1.0, matcher="sgbm").fingerprint()
    assert changed_settings(before, now) == ["--voxel-size: 0.5 -> 1.0"]
    assert changed_settings(now, now) == []
    lines = changed_settings(before, ReconstructSettings().fingerprint())
    assert "--matcher: 'sgbm' -> 'sttr+sgbm'" in lines and "--sttr-refine: '-' -> 1" in lines


def test_each_group_belongs_to_the_package_it_configures():
    owners = {"ingest": "endostereo.pipeline", "matching": "endostereo.matching", "filtering": "endostereo.depth",
              "instruments": "endostereo.instruments", "fusion": "endostereo.fusion", "outputs": "endostereo.sinks",
              "run": "endostereo.pipeline"}
    for name, cls in GROUPS.items():
        assert cls.__module__.startswith(owners[name]), (name, cls.__module__)
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen
    assert flag_of(MatchingSettings, "sttr_refine") == "--sttr-refine"


def test_every_matching_field_belongs_to_exactly_one_part():
    """So a new matching option enters the fingerprint of the runs whose part uses it."""
    from endostereo.matching import settings as matching

    # The sub-pixel step wraps whichever matcher runs: it is a field of every one.
    parts = ("matcher", "subpixel_rounds") + matching._STTR_FIELDS + matching._SGBM_FIELDS + matching._CONSENSUS_FIELDS
    assert sorted(parts) == sorted(f.name for f in dataclasses.fields(MatchingSettings))


def test_poses_given_by_another_path_resume_the_same_run(tmp_path, monkeypatch):
    # "auto" is resolved before a run starts (pipeline.recording.resolve_poses), so fingerprints
    # name the poses used; a unit is part of the run only with a file.
    assert "pose_unit" not in ReconstructSettings.from_values(pose_unit="m").fingerprint()["fusion"]
    poses = tmp_path / "poses.txt"
    monkeypatch.chdir(tmp_path)
    by_name = ReconstructSettings.from_values(poses="poses.txt", pose_unit="cm").fingerprint()["fusion"]
    assert by_name["poses"] == str(poses.resolve()) and by_name["pose_unit"] == "cm"
    assert ReconstructSettings.from_values(poses=str(poses), pose_unit="cm").fingerprint()["fusion"] == by_name


def test_the_threshold_in_force_is_named_by_its_flag_when_a_resume_is_refused():
    lines = changed_settings(ReconstructSettings.from_values(matcher="sgbm").fingerprint(),
                             ReconstructSettings.from_values(matcher="sgbm", min_confidence=0.5).fingerprint())
    assert lines == ["--min-confidence (in force): 0.0 -> 0.5"]


def test_matching_flags_the_matcher_ignores_are_warned_about(caplog):
    import logging

    with caplog.at_level(logging.WARNING, logger="endostereo.pipeline"):
        ReconstructSettings.from_values(matcher="sttr", sgbm_block_size=7, agreed="sgbm").validate()
        ReconstructSettings.from_values(matcher="sgbm", sttr_refine=0).validate()
        ReconstructSettings.from_values(sgbm_block_size=7).validate()  # the consensus uses it: no warning
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warned == ["--matcher sttr ignores --sgbm-block-size, --agreed", "--matcher sgbm ignores --sttr-refine"]


@pytest.mark.parametrize("inert, quiet, words", [
    # a consensus setting where the others leave it nothing to act on; the same setting where it
    # acts, and the others alone at its default: nothing said
    ({"near_disparity_share": 0, "near_disparity_roughness_px": 0.1},
     [{"near_disparity_roughness_px": 0.1}, {"near_disparity_share": 0}],
     ("--near-disparity-roughness", "--near-disparity-share")),
    ({"sttr_scales": 1, "max_spread_downscaled_px": 3.0},
     [{"max_spread_downscaled_px": 3.0}, {"sttr_scales": 1}], ("--max-spread-downscaled", "--sttr-scales 1")),
    ({"sttr_max_width": 0, "max_spread_downscaled_px": 3.0}, [{"sttr_max_width": 0}],
     ("--max-spread-downscaled", "--sttr-max-width 0")),
    ({"sttr_scales": 1, "max_spread_near_px": 3.0}, [{"max_spread_near_px": 3.0}], ("--max-spread-near", "--sttr-scales 1")),
    ({"near_disparity_share": 0, "max_spread_near_px": 3.0}, [{"near_disparity_share": 0}],
     ("--max-spread-near", "--near-disparity-share")),
], ids=["near-disparity-share-0", "spread-one-size", "spread-never-downscaled",
        "near-spread-one-size", "near-spread-share-0"])
def test_a_consensus_setting_that_can_never_act_is_warned_about(caplog, inert, quiet, words):
    import logging

    with caplog.at_level(logging.WARNING, logger="endostereo.pipeline"):
        ReconstructSettings.from_values(**inert).validate()
        for values in quiet:
            ReconstructSettings.from_values(**values).validate()
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and all(word in warned[0] for word in words)


def test_a_downscaled_spread_limit_where_nothing_is_downscaled_leaves_the_fingerprint():
    assert "max_spread_downscaled_px" not in ReconstructSettings.from_values(sttr_max_width=0).fingerprint()["matching"]
    assert "max_spread_downscaled_px" in ReconstructSettings().fingerprint()["matching"]
    assert "max_spread_near_px" not in ReconstructSettings.from_values(near_disparity_share=0).fingerprint()["matching"]
    assert "max_spread_near_px" in ReconstructSettings().fingerprint()["matching"]


def test_a_finished_run_is_taken_only_with_this_format_these_settings_and_frames(tmp_path):
    import json

    from endostereo.pipeline import REPORT_FORMAT_VERSION
    from endostereo.pipeline.journal import finished_report

    settings = ReconstructSettings.from_values(matcher="sgbm")
    report = {"status": "complete", "version": REPORT_FORMAT_VERSION, "settings_fingerprint": settings.fingerprint(),
              "frames": {"selected": 5}}
    (tmp_path / "report.json").write_text(json.dumps(report))
    assert finished_report(tmp_path, settings, 5) == report
    assert finished_report(tmp_path, settings) == report
    assert finished_report(tmp_path, settings, 6) is None  # other frames
    assert finished_report(tmp_path, settings.replace(voxel_size_mm=1.0), 5) is None  # other settings
    assert finished_report(tmp_path, settings.replace(prefetch=9), 5) == report  # run control only
    for other in ({"version": REPORT_FORMAT_VERSION - 1}, {"status": "interrupted"}):
        (tmp_path / "report.json").write_text(json.dumps({**report, **other}))
        assert finished_report(tmp_path, settings, 5) is None
