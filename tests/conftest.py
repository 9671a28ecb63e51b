"""Shared test fixtures: where the reference robot data lives, the robot list, the bench scripts, and
tiny QWM and PPO checkpoints."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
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


@pytest.fixture(scope="session")
def robots_dir() -> Path:
    if not ROBOTS_DIR.is_dir():
        pytest.fail(f"reference robot data not found at {ROBOTS_DIR} (the repository expects ../shared beside it)")
    return ROBOTS_DIR


@pytest.fixture(scope="session")
def actuator_facts(robots_dir) -> dict:
    return json.loads((robots_dir / "actuators.json").read_text())


@pytest.fixture
def load_bench():
    """``load_bench("wm_throughput")``: a fresh module object of ``bench/<name>.py`` (bench/ is no package)."""

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope="session")
def qwm_ckpt(tmp_path_factory):
    """A debug-preset QWM checkpoint trained on go1 and spot with a1 held out (12 collect steps, 2 updates)."""
    from qwm_newton.qwm_trainer import QWMTrainConfig, QWMTrainer

    out = tmp_path_factory.mktemp("qwm")
    tr = QWMTrainer(("go1", "spot"), ("a1",), QWMTrainConfig(preset="debug", num_envs=4, steps=200, seed=2, train_ratio=8.0), out)
    for _ in range(12):
        tr.collect()
    tr._update_credit = 2.0
    tr.update()
    return tr.save()


@pytest.fixture(scope="session")
def ppo_ckpt(tmp_path_factory):
    """A tiny-preset PME-PPO checkpoint trained on go1 and spot with a1 held out (32 env steps)."""
    from qwm_newton.ppo import PRESETS, train_ppo

    out = tmp_path_factory.mktemp("ppo")
    return train_ppo("pme-ppo", ("go1", "spot"), ("a1",), 4, 32, 0, "cpu", out, False, None, PRESETS["tiny"])
