"""bench/command_response.py on the committed Go1 walker: it follows a held forward command and stands for zero (CPU)."""

from __future__ import annotations

from pathlib import Path

WALKER = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors"


def test_the_walker_follows_each_held_command(load_bench):
    rows = load_bench("command_response").command_response(str(WALKER), "go1", ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0)), 2, 120, 50, 0)
    stand, forward = rows
    assert abs(stand["vx"]) < 0.1 and stand["tracking_lin_vel"] > 0.8 and stand["falls"] == 0
    assert 0.3 < forward["vx"] < 0.8 and abs(forward["vy"]) < 0.15 and forward["tracking_lin_vel"] > 0.6
