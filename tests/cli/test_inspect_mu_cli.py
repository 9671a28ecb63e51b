"""``qwm inspect-mu`` in-process (:func:`qwm_cli.invoke_qwm`)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from qwm_cli import invoke_qwm
from toy_stage import MALFORMED, write_template_stage

from qwm_newton.morphology import FEATURE_NAMES, MorphologyNormalizer, cohort_features, compute_mu_raw
from qwm_newton.robots.cohort import ROBOT_IDS, stage_path


def invoke(*args: str):
    return invoke_qwm(["inspect-mu", *args])


def test_table_for_one_robot():
    result = invoke(str(stage_path("spot")))
    assert result.exit_code == 0, result.output
    for name in FEATURE_NAMES:
        assert name in result.stdout
    assert "5.4155" in result.stdout  # Spot's aspect ratio, 0.5957 / 0.11
    # its control facts: one action unit is 0.025 rad, so Go1's trot pattern is scaled by 0.0625 / 0.025 (on the hips
    # x 0.977 for its servo, a little faster than Go1's)
    assert "gait shape" in result.stdout and "0.0250 rad per action unit" in result.stdout
    assert "+2.500" in result.stdout and "+2.443" in result.stdout and "-2.5" not in result.stdout


def test_json_gives_the_control_facts_an_export_is_fed():
    doc = json.loads(invoke(str(stage_path("anymal_c")), "--json").stdout)
    shape = doc["control"]["gait_shape"]
    knees = shape[2::3]  # canonical order: per leg FL, FR, RL, RR its abduction, flexion, knee
    assert knees == [1.0, 1.0, -1.0, -1.0]  # the forward-pointing hind knees of the "X" legs bend the other way
    assert np.allclose(shape[1::3], 1.426, atol=1e-3) and shape[0::3] == [1.0] * 4  # the hips: 1.43 for the damped servo
    assert doc["control"]["action_scale"] == pytest.approx(0.0625)
    assert len(doc["control"]["default_joint_pos"]) == 12


def test_json_for_one_robot():
    result = invoke(str(stage_path("a1")), "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["robot_id"] == "a1" and doc["normalizer"]["cohort"] == list(ROBOT_IDS)
    rows = {r["name"]: r for r in doc["features"]}
    assert list(rows) == list(FEATURE_NAMES)
    raw = compute_mu_raw(stage_path("a1"))
    for name, row in rows.items():
        assert row["raw"] == pytest.approx(getattr(raw, name))
        assert -1.0 <= row["mu"] <= 1.0 and row["out_of_range"] is False
    assert rows["knee_config"]["raw"] == 0.0 and rows["knee_config"]["unit"] == "flag"
    assert rows["hip_offset"]["unit"] == "m" and rows["hip_offset"]["group"] == "kinematics"


def test_out_of_range_is_reported_not_clipped(tmp_path):
    # Normalise B2 with a normalizer fitted without it: its mass lies beyond the other seven.
    norm = tmp_path / "norm.json"
    MorphologyNormalizer.fit([f for r, f in cohort_features().items() if r != "b2"]).save(norm)
    result = invoke(str(stage_path("b2")), "--json", "--normalizer", str(norm))
    assert result.exit_code == 0, result.output
    rows = {r["name"]: r for r in json.loads(result.stdout)["features"]}
    assert rows["log_total_mass"]["mu"] > 1.0 and rows["log_total_mass"]["out_of_range"] is True
    table = invoke(str(stage_path("b2")), "--normalizer", str(norm))
    assert table.exit_code == 0 and "OUT OF RANGE" in table.stdout


def test_toy_stage_outside_the_cohort(tmp_path):
    result = invoke(str(write_template_stage(tmp_path / "toy.usda")), "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["robot_id"] == "toy"
    rows = {r["name"]: r for r in doc["features"]}
    assert rows["log_total_mass"]["raw"] == pytest.approx(math.log(22.0))
    assert rows["aspect_ratio"]["raw"] == pytest.approx(3.0)


def test_cohort_tables_and_json():
    result = invoke("--cohort")
    assert result.exit_code == 0, result.output
    for r in ROBOT_IDS:
        assert r in result.stdout
    assert "leave-one-out summary" in result.stdout and "worst feature" in result.stdout
    doc = json.loads(invoke("--cohort", "--json").stdout)
    assert list(doc["robots"]) == list(ROBOT_IDS)
    assert set(doc["loo"]["summary"]) == set(ROBOT_IDS)
    assert "knee_config" not in doc["loo"]["features"] and len(doc["loo"]["features"]) == 9
    spot = {row["name"]: row for row in doc["robots"]["spot"]["features"]}
    assert spot["aspect_ratio"]["raw"] == pytest.approx(0.5957 / 0.11, rel=1e-4) and spot["aspect_ratio"]["mu"] == 1.0
    assert doc["loo"]["summary"]["spot"]["n_above_threshold"] >= 1


def _one_line_error(result, *parts: str) -> str:
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    for p in parts:
        assert p in lines[0]
    return lines[0]


@pytest.mark.parametrize(
    "case",
    ["no articulation root", "three legs", "five legs", "missing calf", "missing knee joint", "no mass",
     "zero mass", "negative mass", "NaN mass", "NaN joint frame"],
)
def test_malformed_stage_is_one_line_exit_2(tmp_path, case):
    mutate, prim, what = MALFORMED[case]
    path = write_template_stage(tmp_path / "bad.usda", mutate=mutate)
    line = _one_line_error(invoke(str(path)), what)
    assert line.startswith(f"error: {path}: prim {prim}: ")


def test_missing_and_unreadable_files(tmp_path):
    _one_line_error(invoke(str(tmp_path / "nope.usda")), f"error: {tmp_path / 'nope.usda'}: no such file")
    junk = tmp_path / "junk.usda"
    junk.write_text("#usda 1.0\n(\n garbage\n")
    _one_line_error(invoke(str(junk), "--json"), str(junk), "not a readable USD stage")
    bad_norm = tmp_path / "norm.json"
    bad_norm.write_text("{}")
    result = invoke(str(stage_path("go1")), "--normalizer", str(bad_norm))
    _one_line_error(result, str(bad_norm), "not a morphology normalizer")


def test_argument_errors():
    _one_line_error(invoke(), "--cohort")
    _one_line_error(invoke(str(stage_path("go2")), "--cohort"), "not both")


def test_cohort_tables_are_readable_at_80_columns():
    """At 80 columns the robot columns used to be cut to ``anyma…`` and the numbers to ``0.07…``."""
    result = invoke_qwm(["inspect-mu", "--cohort"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output
    assert max(len(line) for line in result.output.splitlines()) <= 80
    for robot in ROBOT_IDS:
        assert f" {robot} " in result.output or result.output.count(robot) >= 2, robot
    assert "0.0756" in result.output and "(-0.75)" in result.output  # anymal_b's hip offset, raw and normalised


def test_the_normalizer_of_a_checkpoint_or_an_exported_policy(qwm_ckpt, tmp_path):
    """--normalizer CKPT / policy.pt: the training cohort's normaliser (go1, spot), said in the output; mu of
    go1 then lies in [-1, 1] and A1's mass, below the cohort's, outside it."""
    from qwm_newton.eval.evaluate import export_policy

    exported = export_policy(qwm_ckpt, tmp_path / "policy.pt")
    for source in (qwm_ckpt, exported):
        result = invoke(str(stage_path("a1")), "--json", "--normalizer", str(source))
        assert result.exit_code == 0, result.output
        doc = json.loads(result.stdout)
        assert doc["normalizer"]["cohort"] == ["go1", "spot"] and str(source) in doc["normalizer"]["source"]
        rows = {r["name"]: r for r in doc["features"]}
        assert rows["log_total_mass"]["mu"] < -1.0 and rows["log_total_mass"]["out_of_range"] is True
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"not a zip")
    _one_line_error(invoke(str(stage_path("a1")), "--normalizer", str(foreign)), str(foreign), "not a qwm export")
