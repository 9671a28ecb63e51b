"""Physical Morphology Encoder: feature definitions, physical values of the shipped robots,
min-max normalisation and leave-one-out z-scores."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest
from toy_stage import (
    TOY_EFFORTS,
    TOY_FOOT_FROM_KNEE,
    TOY_HAA_X,
    TOY_HAA_Y,
    TOY_HIP_OFFSET,
    TOY_KNEE_FROM_HFE,
    TOY_MASSES,
    source_legs,
    write_template_stage,
)

from qwm_newton.errors import QwmInputError
from qwm_newton.morphology import (
    CONTINUOUS_FEATURES,
    FEATURE_NAMES,
    FEATURES,
    MorphologyFeatures,
    MorphologyNormalizer,
    cohort_features,
    compute_mu_raw,
    default_cohort_normalizer,
    knee_directions,
    leave_one_out_zscores,
)
from qwm_newton.morphology.features import GRAVITY
from qwm_newton.robots import template as T
from qwm_newton.robots.cohort import ROBOT_IDS
from qwm_newton.robots.stage import read_robot_stage

EXPECTED_KNEE = {r: (1.0 if r.startswith("anymal") else 0.0) for r in ROBOT_IDS}
"""shared/robots/README.md, "Knee direction convention": ANYmal B/C/D knees point toward the body centre (X);
A1, Go1, Go2, B2 and Spot knees all point backward (dog-like)."""

SPOT_KNEE_PEAK_NM = 113.236015
"""Spot's knee limit is angle-dependent (30.6025 ... 113.236015 N*m, actuators.json knee_note);
the stages carry the peak, flagged in their provenance notes."""


def test_import_stays_light():
    code = (
        "import sys, qwm_newton.morphology, qwm_newton.robots.stage; "
        "print(sorted({'pxr', 'newton', 'warp', 'torch'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_feature_table():
    assert len(FEATURES) == 10
    assert FEATURE_NAMES == tuple(f.name for f in fields(MorphologyFeatures))[1:]
    groups = [f.group for f in FEATURES]
    assert groups == ["kinematics"] * 4 + ["geometry"] * 3 + ["dynamics"] * 2 + ["actuation"]
    assert CONTINUOUS_FEATURES == tuple(n for n in FEATURE_NAMES if n != "knee_config")
    assert all(f.unit for f in FEATURES)


# ----------------------------------------------------------------------------- toy robot


def test_toy_features_have_the_defined_values(tmp_path):
    mu = compute_mu_raw(write_template_stage(tmp_path / "toy.usda"))
    total = TOY_MASSES["base"] + 4 * (TOY_MASSES["hip"] + TOY_MASSES["thigh"] + TOY_MASSES["calf"])
    expected = {
        "hip_offset": TOY_HIP_OFFSET,
        # Lever arms are measured perpendicular to the proximal joint axis (base y here):
        # the thigh's 0.02 m outboard offset along that axis does not lengthen it.
        "thigh_length": -TOY_KNEE_FROM_HFE[2],
        "calf_length": math.hypot(TOY_FOOT_FROM_KNEE[0], TOY_FOOT_FROM_KNEE[2]),
        "knee_config": 0.0,
        "hip_longitudinal": 2 * TOY_HAA_X,
        "hip_lateral": 2 * TOY_HAA_Y,
        "aspect_ratio": TOY_HAA_X / TOY_HAA_Y,
        "log_total_mass": math.log(total),
        "trunk_mass_fraction": TOY_MASSES["base"] / total,
        "torque_to_weight": np.mean(list(TOY_EFFORTS.values())) / (total * GRAVITY),
    }
    for name, value in expected.items():
        assert getattr(mu, name) == pytest.approx(value, rel=1e-6), name
    assert mu.robot_id == "toy"
    np.testing.assert_allclose(MorphologyFeatures.from_array("toy", mu.as_array()).as_array(), mu.as_array())


def test_knee_flag_follows_kinematics_not_names(tmp_path):
    # Same robot id and names; only the default pose changes the knee flag.
    dog = compute_mu_raw(write_template_stage(tmp_path / "dog.usda", robot_id="anymal_x"))
    x = compute_mu_raw(write_template_stage(tmp_path / "x.usda", robot_id="a1", knees="x"))
    assert dog.knee_config == 0.0 and x.knee_config == 1.0
    offsets = knee_directions(read_robot_stage(tmp_path / "x.usda"))
    assert offsets["FL"] < 0 and offsets["FR"] < 0 and offsets["RL"] > 0 and offsets["RR"] > 0


def test_knee_configuration_outside_the_family_is_rejected(tmp_path):
    def all_forward(stage, root):
        for leg in T.LEG_NAMES:
            stage.GetPrimAtPath(f"{root}/joints/{leg}_hip_flexion").GetAttribute(T.ATTR_DEFAULT_POS).Set(-0.8)
            stage.GetPrimAtPath(f"{root}/joints/{leg}_knee").GetAttribute(T.ATTR_DEFAULT_POS).Set(1.5)

    path = write_template_stage(tmp_path / "fwd.usda", mutate=all_forward)
    with pytest.raises(QwmInputError, match="neither X nor dog-like") as err:
        compute_mu_raw(path)
    assert err.value.path == str(path) and err.value.prim == "/toy"


# ----------------------------------------------------------------------------- shipped robots


@pytest.fixture(scope="module")
def shipped() -> dict[str, MorphologyFeatures]:
    return cohort_features()


def mu_of(robot_id: str) -> MorphologyFeatures:
    """One shipped robot's features (cached), so per-robot tests do not need the whole cohort."""
    return cohort_features([robot_id])[robot_id]


@pytest.fixture(scope="module")
def newton_base_and_total(robots_dir) -> dict[str, tuple[float, float]]:
    """(base mass, total mass) of each description read by Newton with fixed links merged."""
    import newton
    import warp as wp

    wp.config.quiet = True
    out = {}
    for r in ROBOT_IDS:
        builder = newton.ModelBuilder()
        builder.default_shape_cfg.density = 0.0  # masses from <inertial> only, as in docs/robots.md
        path = str(robots_dir / (f"{r}.urdf" if r.startswith("anymal") else f"{r}.xml"))
        if r.startswith("anymal"):
            builder.add_urdf(path, floating=True, collapse_fixed_joints=True)
        else:  # spot's collision meshes are not shipped; masses do not depend on them
            builder.add_mjcf(path, collapse_fixed_joints=True, parse_meshes=False)
        assert builder.body_count == T.NUM_BODIES
        out[r] = (float(builder.body_mass[0]), float(sum(builder.body_mass)))
    return out


def _sagittal_rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about +y


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_shipped_mu_equals_source_descriptions(robot_id, actuator_facts, newton_base_and_total):
    f = actuator_facts[robot_id]
    legs = {leg: f["geometry"]["legs"][src] for leg, src in source_legs(robot_id).items()}
    mu = mu_of(robot_id)
    fl = {k: np.array(v) for k, v in legs["FL"].items() if k.endswith("_xyz")}

    hip_offset = np.linalg.norm(fl["hip_flexion_joint_xyz"] - fl["hip_abduction_joint_xyz"])
    assert mu.hip_offset == pytest.approx(hip_offset, abs=3e-5)
    assert mu.thigh_length == pytest.approx(legs["FL"]["thigh_length_sagittal_xz"], abs=3e-5)
    assert mu.calf_length == pytest.approx(legs["FL"]["calf_length_sagittal_xz_to_foot_center"], abs=3e-5)
    haa = {leg: np.array(g["hip_abduction_joint_xyz"]) for leg, g in legs.items()}
    lon = 0.5 * (haa["FL"][0] - haa["RL"][0] + haa["FR"][0] - haa["RR"][0])
    lat = 0.5 * (haa["FL"][1] - haa["FR"][1] + haa["RL"][1] - haa["RR"][1])
    assert mu.hip_longitudinal == pytest.approx(lon, abs=3e-5)
    assert mu.hip_lateral == pytest.approx(lat, abs=3e-5)
    assert mu.aspect_ratio == pytest.approx(lon / lat, rel=1e-4)

    total = f["total_mass_kg"]["value"]
    base, newton_total = newton_base_and_total[robot_id]
    assert newton_total == pytest.approx(total, rel=1e-6)
    assert mu.log_total_mass == pytest.approx(math.log(total), abs=1e-6)
    assert mu.trunk_mass_fraction == pytest.approx(base / total, rel=1e-5)

    limits = dict(f["effort_limit_Nm"])
    if robot_id == "spot":
        assert limits["knee"] is None
        limits["knee"] = SPOT_KNEE_PEAK_NM
    per_joint = [limits[kind] for kind in T.JOINT_KINDS] * T.NUM_LEGS
    assert mu.torque_to_weight == pytest.approx(np.mean(per_joint) / (total * 9.81), rel=1e-6)
    assert mu.knee_config == EXPECTED_KNEE[robot_id]


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_knee_flag_from_independent_sagittal_kinematics(robot_id, actuator_facts):
    """Rotate each source leg about base +y (all flexion/knee axes at zero pose) by the
    actuators.json default angles and read off which side of the hip->foot line the knee is."""
    f = actuator_facts[robot_id]
    default = f["default_joint_pos"]["values_rad"]
    group_of = {j: g for g, js in f["joint_groups"].items() for j in js}
    sides = {}
    for leg, src in source_legs(robot_id).items():
        g = {k: np.array(v) for k, v in f["geometry"]["legs"][src].items() if k.endswith("_xyz")}
        angles = {group_of[j]: default[j] for j in default if j in group_of and j.lower().startswith(src.lower())}
        R1 = _sagittal_rotation(angles["hip_flexion"])
        R12 = R1 @ _sagittal_rotation(angles["knee"])
        hip = g["hip_flexion_joint_xyz"]
        knee = hip + R1 @ (g["knee_joint_xyz"] - hip)
        foot = knee + R12 @ (g["foot_sphere_center_xyz"] - g["knee_joint_xyz"])
        line_x = hip[0] + (foot[0] - hip[0]) * (knee[2] - hip[2]) / (foot[2] - hip[2])
        sides[leg] = "forward" if knee[0] > line_x else "backward"
    if EXPECTED_KNEE[robot_id] == 1.0:
        assert sides == {"FL": "backward", "FR": "backward", "RL": "forward", "RR": "forward"}
    else:
        assert set(sides.values()) == {"backward"}
    assert mu_of(robot_id).knee_config == EXPECTED_KNEE[robot_id]


def test_spot_aspect_ratio(shipped):
    assert mu_of("spot").aspect_ratio == pytest.approx(0.5957 / 0.11, rel=1e-4)
    assert mu_of("spot").aspect_ratio == pytest.approx(5.4, abs=0.05)
    # Spot has the most elongated footprint of the cohort.
    assert max(shipped, key=lambda r: shipped[r].aspect_ratio) == "spot"


# ----------------------------------------------------------------------------- normaliser


def _features(robot_id: str, **values) -> MorphologyFeatures:
    base = dict.fromkeys(FEATURE_NAMES, 1.0)
    base.update(values)
    return MorphologyFeatures(robot_id, **base)


def test_normalizer_maps_cohort_onto_unit_interval():
    a = _features("a", hip_offset=0.1, log_total_mass=2.0, knee_config=0.0)
    b = _features("b", hip_offset=0.3, log_total_mass=4.0, knee_config=1.0)
    c = _features("c", hip_offset=0.2, log_total_mass=3.5, knee_config=0.0)
    psi = MorphologyNormalizer.fit([a, b, c])
    i, j, k = (FEATURE_NAMES.index(n) for n in ("hip_offset", "log_total_mass", "knee_config"))
    mu_a, out_a = psi.transform(a)
    mu_c, _ = psi.transform(c)
    assert mu_a[i] == -1.0 and psi.transform(b)[0][i] == 1.0 and mu_c[i] == pytest.approx(0.0)
    assert mu_c[j] == pytest.approx(0.5) and mu_a[k] == -1.0
    # Features constant over the cohort map to 0 ...
    const = [n for n in range(10) if n not in (i, j, k)]
    assert np.all(mu_a[const] == 0.0) and not out_a.any()
    # ... and are flagged (not clipped) when a new robot differs.
    new = _features("new", hip_offset=0.5, aspect_ratio=2.0, log_total_mass=3.0)
    mu, out = psi.transform(new)
    assert mu[i] == pytest.approx(3.0) and out[i]
    assert mu[FEATURE_NAMES.index("aspect_ratio")] == 0.0 and out[FEATURE_NAMES.index("aspect_ratio")]
    assert not out[j]
    np.testing.assert_allclose(psi.inverse(psi.transform(c)[0]), c.as_array())


def test_normalizer_round_trip(tmp_path, shipped):
    psi = MorphologyNormalizer.fit(list(shipped.values()))
    assert MorphologyNormalizer.from_dict(json.loads(json.dumps(psi.to_dict()))) == psi
    path = tmp_path / "model" / "mu_normalizer.json"
    psi.save(path)
    assert MorphologyNormalizer.load(path) == psi
    assert [p.name for p in path.parent.iterdir()] == ["mu_normalizer.json"]  # no temp file left
    for r, f in shipped.items():
        mu, out = psi.transform(f)
        assert not out.any() and np.all(np.abs(mu) <= 1.0 + 1e-12), r
    assert psi == default_cohort_normalizer()
    assert psi.robots == ROBOT_IDS


@pytest.mark.parametrize(
    "content, what",
    [
        ("{not json", "invalid JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"format": "something-else"}', "format"),
        (None, "feature list"),  # features renamed
        (None, "'lo' must"),  # wrong length
        (None, "finite"),  # NaN bound
        (None, "'lo' exceeds 'hi'"),
    ],
)
def test_normalizer_load_rejects_malformed_files(tmp_path, content, what):
    if content is None:
        d = MorphologyNormalizer.fit([_features("a", hip_offset=0.1), _features("b", hip_offset=0.2)]).to_dict()
        if what == "feature list":
            d["features"][0] = "leg_length"
        elif what == "'lo' must":
            d["lo"] = d["lo"][:-1]
        elif what == "finite":
            d["hi"][2] = float("nan")
        else:
            d["lo"][0] = 1.0
        content = json.dumps(d)
    path = tmp_path / "norm.json"
    path.write_text(content)
    with pytest.raises(QwmInputError) as err:
        MorphologyNormalizer.load(path)
    assert what in str(err.value) and str(err.value).startswith(str(path))
    with pytest.raises(QwmInputError, match="no such file"):
        MorphologyNormalizer.load(tmp_path / "missing.json")


@pytest.mark.parametrize("held_out", ["b2", "anymal_b", "a1", "spot"])
def test_held_out_robot_normalised_by_the_other_seven(held_out, shipped):
    train = [f for r, f in shipped.items() if r != held_out]
    psi = MorphologyNormalizer.fit(train)
    assert held_out not in psi.robots and len(psi.robots) == 7
    x = shipped[held_out].as_array()
    values = np.stack([f.as_array() for f in train])
    lo, hi = values.min(axis=0), values.max(axis=0)
    mu, out = psi.transform(shipped[held_out])
    np.testing.assert_allclose(mu, 2 * (x - lo) / (hi - lo) - 1)  # no feature is constant over seven
    np.testing.assert_array_equal(out, (x < lo) | (x > hi))
    np.testing.assert_array_equal(out, np.abs(mu) > 1)
    if held_out == "b2":  # the heaviest robot: ln(83.5 kg) beyond ANYmal-C's ln(52.1 kg)
        k = FEATURE_NAMES.index("log_total_mass")
        assert mu[k] > 1 and out[k]
    if held_out == "spot":  # the most elongated footprint
        assert mu[FEATURE_NAMES.index("aspect_ratio")] > 1


# ----------------------------------------------------------------------------- LOO z-scores


def test_loo_zscores_on_a_hand_built_cohort():
    # hip_offset: 1, 2, 3, 6. For d: others 1, 2, 3 -> mean 2, sample std 1 -> z = 4.
    # For a: others 2, 3, 6 -> mean 11/3, sample var ((5/3)^2 + (2/3)^2 + (7/3)^2) / 2 = 13/3.
    # thigh_length constant 0.5 over everyone -> z = 0. calf_length: 0.2, 0.2, 0.2, 0.3 ->
    # d deviates from a zero-spread reference (z = +inf); a, b, c: others {0.2, 0.2, 0.3}.
    # knee_config varies wildly but is excluded.
    cohort = {
        r: _features(r, hip_offset=h, thigh_length=0.5, calf_length=c, knee_config=k)
        for r, h, c, k in (("a", 1.0, 0.2, 0.0), ("b", 2.0, 0.2, 1.0), ("c", 3.0, 0.2, 0.0), ("d", 6.0, 0.3, 1.0))
    }
    loo = leave_one_out_zscores(cohort)
    assert loo.features == CONTINUOUS_FEATURES and "knee_config" not in loo.features
    z = {r: loo.z_of(r) for r in cohort}
    assert z["d"]["hip_offset"] == pytest.approx(4.0)
    assert z["a"]["hip_offset"] == pytest.approx((1 - 11 / 3) / math.sqrt(13 / 3))
    var_b = ((1 - 10 / 3) ** 2 + (3 - 10 / 3) ** 2 + (6 - 10 / 3) ** 2) / 2  # b: others 1, 3, 6
    assert z["b"]["hip_offset"] == pytest.approx((2 - 10 / 3) / math.sqrt(var_b))
    assert all(z[r]["thigh_length"] == 0.0 for r in cohort)
    assert z["d"]["calf_length"] == math.inf
    s = math.sqrt(((0.2 - 0.7 / 3) ** 2 * 2 + (0.3 - 0.7 / 3) ** 2) / 2)
    assert z["a"]["calf_length"] == pytest.approx((0.2 - 0.7 / 3) / s)
    np.testing.assert_allclose(loo.reference_mean[3, 0], 2.0)
    np.testing.assert_allclose(loo.reference_std[3, 0], 1.0)

    d = loo.summary_of("d")
    assert d.max_abs_z == math.inf and d.worst_feature == "calf_length" and d.n_above == 2
    a = loo.summary_of("a")
    za = np.abs(list(z["a"].values()))
    assert a.mean_abs_z == pytest.approx(za.mean()) and a.max_abs_z == pytest.approx(za.max())
    assert a.worst_feature == "hip_offset" and a.n_above == int(np.sum(za > 1.5))
    with pytest.raises(ValueError):
        leave_one_out_zscores({"a": cohort["a"], "b": cohort["b"]})


def test_loo_zscores_of_the_shipped_cohort(shipped):
    loo = leave_one_out_zscores(shipped)
    assert loo.robots == ROBOT_IDS and loo.z.shape == (8, 9) and np.all(np.isfinite(loo.z))
    for i, r in enumerate(ROBOT_IDS):
        cols = [FEATURE_NAMES.index(f) for f in loo.features]
        others = np.stack([shipped[o].as_array()[cols] for o in ROBOT_IDS if o != r])
        np.testing.assert_allclose(loo.z[i], (loo.values[i] - others.mean(0)) / others.std(0, ddof=1))
    # Spot's footprint and B2's mass are the cohort's outliers on those features.
    assert loo.z_of("spot")["aspect_ratio"] > 1.5
    assert loo.z_of("b2")["log_total_mass"] > 1.0
