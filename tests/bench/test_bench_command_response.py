"""bench/command_response.py on the committed Go1 walker: it follows a held forward command and stands for zero (CPU)."""

from __future__ import annotations

from pathlib import Path

WALKER = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors"


def test_the_walker_follows_each_held_command(load_bench):
    rows = load_bench("command_response").command_response(str(WALKER), "go1", ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0)), 2, 120, 50, 0)
    stand, forward = rows
    assert abs(stand["vx"]) < 0.1 and stand["tracking_lin_vel"] > 0.8 and stand["falls"] == 0
    assert 0.3 < forward["vx"] < 0.8 and abs(forward["vy"]) < 0.15 and forward["tracking_lin_vel"] > 0.6


def test_an_untrained_gait_policy_trots_forward_and_reports_its_modulations(load_bench, tmp_path):
    """A QWM policy with the trot generator (gait.kind=trot) whose actor has barely trained outputs ~0 modulations,
    so in the evaluation env the generator's trot moves Go1 forward whatever the command."""
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=2, steps=100, seed=0, train_ratio=8.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1",), (), cfg, tmp_path)
    for _ in range(4):
        tr.collect()
    ckpt = tr.save()
    (row,) = load_bench("command_response").command_response(str(ckpt), "go1", ((0.0, 0.0, 0.0),), 2, 150, 60, 0)
    assert row["vx"] > 0.15 and row["falls"] == 0
    assert all(abs(u) < 0.3 for u in row["gait_modulation"])


def test_several_checkpoints_of_a_run_make_a_trace_ordered_by_env_steps(load_bench, tmp_path, monkeypatch):
    """Two checkpoints of one run, given newest first: one ``command_response_trace`` report whose probes carry each
    checkpoint's own counters, oldest first, and whose rows are that checkpoint's own response (the untrained gait
    policy's generator trots Go1 forward at both)."""
    import json
    import sys

    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=2, steps=100, seed=0, train_ratio=8.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1",), (), cfg, tmp_path / "run")
    tr.collect()
    first = tr.save()
    for _ in range(8):  # one replayed sequence (the debug preset's 8 steps) per env
        tr.collect()
    tr.run_updates(1)
    second = tr.save()
    out = tmp_path / "trace.json"
    argv = ["command_response.py", str(second), str(first), "--commands", "0", "0", "0", "--num-envs", "2", "--steps", "120",
            "--settle", "50", "--commit", "abc1234", "--what", "a debug run", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    load_bench("command_response").main()
    report = json.loads(out.read_text())
    assert report["bench"] == "command_response_trace" and (report["commit"], report["run"], report["device"]) == ("abc1234", "a debug run", "cpu")
    early, late = report["checkpoints"]
    assert (early["checkpoint"], late["checkpoint"]) == (str(first), str(second))
    assert 0 < early["env_steps"] < late["env_steps"] and (early["updates"], late["updates"]) == (0, 1)
    for probe in (early, late):
        (row,) = probe["rows"]
        assert row["command"] == [0.0, 0.0, 0.0] and row["vx"] > 0.15 and row["falls"] == 0
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_reached_reads_each_command_along_its_own_axis(load_bench):
    reached = load_bench("command_response").reached
    row = {"vx": -0.6, "vy": 0.1, "wz": 0.3}
    assert reached({**row, "command": [-0.5, 0.0, 0.0]}) == ("vx", -0.6)
    assert reached({**row, "command": [0.2, 0.5, 0.0]}) == ("vy", 0.1)
    assert reached({**row, "command": [0.0, 0.0, 0.5]}) == ("wz", 0.3)
    assert reached({**row, "command": [0.5, 0.0, 0.5]}) == ("vx", -0.6)  # a walk with a turn: its linear axis
