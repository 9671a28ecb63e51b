"""Shared test fixtures: where the reference robot data lives, the robot list, the bench scripts, and
tiny QWM and PPO checkpoints."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
"""The repository root."""
FIXTURES = REPO / "tests" / "fixtures"
"""Committed test data (the walking Go1 PPO policy, ``ppo_go1_walker.safetensors``)."""
SHARED = REPO.parent / "shared"
ROBOTS_DIR = SHARED / "robots"

DESCRIPTION_FILES = {
    "anymal_b": "anymal_b.urdf",
    "anymal_c": "anymal_c.urdf",
    "anymal_d": "anymal_d.urdf",
    "a1": "a1.xml",
    "go1": "go1.xml",
    "go2": "go2.xml",
    "b2": "b2.xml",
    "spot": "spot.xml",
}


REQUIRE_SHARED = "QWM_REQUIRE_SHARED"
"""Environment variable: when set (``.ci/run`` sets it), a missing ``../shared/robots`` fails instead of skipping."""


@pytest.fixture(scope="session")
def robots_dir() -> Path:
    """``../shared/robots``: the published descriptions of the eight cohort robots and their actuator facts
    (sources in its README). A plain clone has none: the tests that compare against them skip, the rest run."""
    if not ROBOTS_DIR.is_dir():
        message = (
            f"needs the reference robot descriptions in {ROBOTS_DIR} (../shared/robots beside the repository: "
            "the eight published MJCF/URDF files and actuators.json)"
        )
        if os.environ.get(REQUIRE_SHARED):
            pytest.fail(message)
        pytest.skip(message)
    return ROBOTS_DIR


@pytest.fixture(scope="session")
def actuator_facts(robots_dir) -> dict:
    return json.loads((robots_dir / "actuators.json").read_text())


def toy_quadruped_urdf(thigh_mass: str = "1.0", thigh_ixx: str = "0.002", base_mass: str = "6.0") -> str:
    """A small template quadruped written here (no reference data needed): a box base, four legs of
    hip (x axis), thigh and calf (y axis) on 0.2 m segments, sphere feet, knees bent by their limits.
    ``thigh_mass``, ``thigh_ixx`` and ``base_mass`` are the URDF's own strings (a test may give "NaN")."""
    legs = {"FL": (0.25, 0.1), "FR": (0.25, -0.1), "RL": (-0.25, 0.1), "RR": (-0.25, -0.1)}
    link = (
        '<link name="{name}"><inertial><origin xyz="{com}"/><mass value="{m}"/>'
        '<inertia ixx="{ixx}" iyy="{i}" izz="{i}" ixy="0" ixz="0" iyz="0"/></inertial>{collision}</link>'
    )
    parts = [
        '<robot name="toy">',
        link.format(name="base", com="0 0 0", m=base_mass, ixx="0.02", i="0.06",
                    collision='<collision><geometry><box size="0.6 0.2 0.1"/></geometry></collision>'),
    ]
    for leg, (x, y) in legs.items():
        side = 0.06 if y > 0 else -0.06
        segments = (
            ("hip", "base", f"{x} {y} 0", "1 0 0", "-0.8 0.8", "0.5", "0.0004", ""),
            ("thigh", f"{leg}_hip", f"0 {side} 0", "0 1 0", "-1.0 2.5", thigh_mass, thigh_ixx, ""),
            ("calf", f"{leg}_thigh", "0 0 -0.2", "0 1 0", "-2.6 -0.9", "0.2", "0.0004",
             '<collision><origin xyz="0 0 -0.2"/><geometry><sphere radius="0.02"/></geometry></collision>'),
        )
        for seg, parent, origin, axis, limits, m, ixx, collision in segments:
            lower, upper = limits.split()
            parts.append(link.format(name=f"{leg}_{seg}", com="0 0 -0.1", m=m, ixx=ixx, i="0.0004", collision=collision))
            parts.append(
                f'<joint name="{leg}_{seg}_joint" type="revolute"><parent link="{parent}"/><child link="{leg}_{seg}"/>'
                f'<origin xyz="{origin}"/><axis xyz="{axis}"/>'
                f'<limit lower="{lower}" upper="{upper}" effort="20" velocity="20"/></joint>'
            )
    parts.append("</robot>")
    return "\n".join(parts)


@pytest.fixture
def toy_urdf(tmp_path):
    """``toy_urdf(name, **kw)``: write :func:`toy_quadruped_urdf` to ``tmp_path/name.urdf`` and return the path."""

    def write(name: str = "toy", **kw) -> Path:
        path = tmp_path / f"{name}.urdf"
        path.write_text(toy_quadruped_urdf(**kw))
        return path

    return write


TOY_GAINS = ["--stiffness", "20", "--damping", "0.5"]
"""Command-line gains for the toy quadruped (its URDF gives effort limits, no PD gains)."""


@pytest.fixture
def load_bench():
    """``load_bench("wm_throughput")``: a fresh module object of ``bench/<name>.py`` (bench/ is no package)."""

    def load(name: str):
        path = REPO / "bench" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def qwm_ckpt(tmp_path_factory):
    """A debug-preset QWM checkpoint trained on go1 and spot with a1 held out (12 collect steps, 2 updates)."""
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    out = tmp_path_factory.mktemp("qwm")
    tr = QWMTrainer(("go1", "spot"), ("a1",), QWMTrainConfig(preset="debug", num_envs=4, steps=200, seed=2, train_ratio=8.0), out)
    for _ in range(12):
        tr.collect()
    tr.run_updates(2)
    return tr.save()


@pytest.fixture(scope="session")
def ppo_ckpt(tmp_path_factory):
    """A tiny-preset PME-PPO checkpoint trained on go1 and spot with a1 held out (32 env steps)."""
    from qwm_newton.learning.ppo import PRESETS, train_ppo

    out = tmp_path_factory.mktemp("ppo")
    return train_ppo("pme-ppo", ("go1", "spot"), ("a1",), 4, 32, 0, "cpu", out, False, None, PRESETS["tiny"])
