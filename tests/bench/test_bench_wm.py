"""bench/wm_throughput.py on CPU: the synthetic-replay path, the variant order, a failing variant recorded."""

import json
import sys

import pytest


def test_synthetic_replay_times_the_variants_in_order_and_records_a_failing_one(tmp_path, monkeypatch, load_bench):
    from qwm_newton.learning.world_model.agent import QWMAgent

    def broken_compile(self, mode="default", backend="inductor"):
        raise RuntimeError("no compiler here\nsecond line")

    monkeypatch.setattr(QWMAgent, "compile", broken_compile)
    out = tmp_path / "wm.json"
    monkeypatch.setattr(sys, "argv", [
        "wm_throughput.py", "--preset", "debug", "--num-envs", "4", "--updates", "2", "--synthetic-replay",
        "--variants", "update_compiled,eager", "--device", "cpu", "--out", str(out),
    ])
    load_bench("wm_throughput").main()
    results = json.loads(out.read_text())
    assert results["synthetic_replay"] is True and results["batch"] == [4, 8]  # the debug preset's 4 x 8
    assert "iteration_env_steps_per_s" not in results  # no simulator, no full iterations
    assert results["error_update_compiled"] == "RuntimeError: no compiler here"
    assert "grad_steps_per_s_update_compiled" not in results
    assert results["grad_steps_per_s"] > 0  # eager still ran after the failure
    assert list(results).index("error_update_compiled") < list(results).index("grad_steps_per_s")


def _synthetic_eager(tmp_path, monkeypatch, load_bench, *sets: str) -> dict:
    """One eager update of the debug preset on a synthetic replay with ``--set`` items ``sets``: the results JSON."""
    out = tmp_path / "wm.json"
    monkeypatch.setattr(sys, "argv", [
        "wm_throughput.py", "--preset", "debug", "--num-envs", "4", "--updates", "1", "--synthetic-replay", "--variants", "eager",
        *[arg for item in sets for arg in ("--set", item)], "--device", "cpu", "--out", str(out),
    ])
    load_bench("wm_throughput").main()
    return json.loads(out.read_text())


def test_set_overrides_the_world_model_config_and_is_recorded(tmp_path, monkeypatch, load_bench):
    results = _synthetic_eager(tmp_path, monkeypatch, load_bench, "replay.batch_size=2", "behavior.algorithm=ppo")
    assert results["batch"] == [2, 8] and results["overrides"] == ["replay.batch_size=2", "behavior.algorithm=ppo"]
    assert results["grad_steps_per_s"] > 0


def test_the_synthetic_replay_keeps_gait_phases_for_a_policy_with_the_generator(tmp_path, monkeypatch, load_bench):
    """The default preset's update (the trot generator: imagination starts from each step's gait phase) is timed on a
    synthetic replay too; without the phases it failed."""
    results = _synthetic_eager(tmp_path, monkeypatch, load_bench, "gait.kind=trot", "behavior.algorithm=ppo")
    assert "error" not in results and results["grad_steps_per_s"] > 0


def test_a_bad_set_is_a_one_line_error(tmp_path, monkeypatch, capsys, load_bench):
    monkeypatch.setattr(sys, "argv", ["wm_throughput.py", "--preset", "debug", "--synthetic-replay", "--device", "cpu",
                                      "--set", "behavior.nosuch=1", "--out", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit) as exc:
        load_bench("wm_throughput").main()
    assert exc.value.code == 2 and "unknown world-model config key 'behavior.nosuch'" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_an_unknown_variant_is_refused(tmp_path, monkeypatch, load_bench):
    monkeypatch.setattr(sys, "argv", ["wm_throughput.py", "--preset", "debug", "--num-envs", "4", "--synthetic-replay",
                                      "--variants", "eager,fastest", "--device", "cpu", "--out", str(tmp_path / "x.json")])
    with pytest.raises(SystemExit) as exc:
        load_bench("wm_throughput").main()
    assert exc.value.code == 2


def test_host_syncs_counts_the_sync_warnings_and_restores_the_debug_mode(monkeypatch, load_bench):
    import warnings

    import torch

    modes = []
    monkeypatch.setattr(torch.cuda, "set_sync_debug_mode", modes.append)
    bench = load_bench("wm_throughput")

    def step():  # what CUDA's "warn" mode emits per sync, twice, and an unrelated warning
        for _ in range(2):
            warnings.warn("called a synchronizing CUDA operation", UserWarning)
        warnings.warn("something else", DeprecationWarning)

    assert bench.host_syncs(step) == 2
    assert modes == ["warn", "default"]

    def failing():
        raise RuntimeError("update failed")

    with pytest.raises(RuntimeError):
        bench.host_syncs(failing)
    assert modes[-1] == "default"  # the debug mode is off again after a failing update
