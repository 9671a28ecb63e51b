"""``qwm study latents``: the latent analysis's math on synthetic data, and the command on a tiny QWM checkpoint (CPU)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.studies.latents import LatentsConfig, between_robot_variance_fraction, plot_embeddings, silhouette_by_label

WALKER = "tests/fixtures/ppo_go1_walker.safetensors"


def _clusters(rng, centres, per, std):
    x = np.concatenate([c + std * rng.standard_normal((per, len(c))) for c in centres])
    return x, np.repeat(np.arange(len(centres)), per)


def test_the_silhouette_is_near_1_for_separate_clusters_and_near_0_for_labels_of_one_distribution():
    rng = np.random.default_rng(0)
    centres = 10.0 * np.eye(5)[:3]
    x, labels = _clusters(rng, centres, 60, 0.1)
    assert silhouette_by_label(x, labels) > 0.9
    blob = rng.standard_normal((300, 5))
    assert abs(silhouette_by_label(blob, rng.integers(0, 3, 300))) < 0.05
    assert silhouette_by_label(x, np.zeros(len(x), int)) is None  # one label: undefined


def test_the_variance_fraction_is_1_for_point_masses_0_for_shuffled_labels_and_matches_a_hand_computed_value():
    rng = np.random.default_rng(1)
    masses = np.repeat(rng.standard_normal((4, 6)), 25, axis=0)
    assert between_robot_variance_fraction(masses, np.repeat(np.arange(4), 25)) == pytest.approx(1.0, abs=1e-12)
    blob = rng.standard_normal((2000, 8))
    shuffled = rng.permutation(np.repeat(np.arange(4), 500))
    assert 0.0 <= between_robot_variance_fraction(blob, shuffled) < 0.05
    # dim 0: mean 3, total 9+1+1+9 = 20, group means 1 and 5: between 2*4 + 2*4 = 16; dim 1: total 2, between 0
    x = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 1.0], [6.0, -1.0]])
    assert between_robot_variance_fraction(x, np.array([0, 0, 1, 1])) == pytest.approx(16.0 / 22.0, rel=1e-12)
    assert between_robot_variance_fraction(x[:, 0], np.array([0, 0, 1, 1])) == pytest.approx(0.8, rel=1e-12)
    assert np.isnan(between_robot_variance_fraction(np.ones((5, 3)), np.array([0, 0, 1, 1, 1])))


def test_a_config_with_a_non_positive_count_is_an_input_error():
    with pytest.raises(QwmInputError, match="must be positive"):
        LatentsConfig(trajectories=0)
    with pytest.raises(QwmInputError, match="--max-points"):
        LatentsConfig(max_points=3)


def test_cli_latents_writes_its_files_with_trajectories_x_steps_samples_per_robot(qwm_ckpt, tmp_path):
    out = tmp_path / "latents"
    result = invoke_qwm(["study", "latents", str(qwm_ckpt), "-o", str(out), "--trajectories", "4", "--steps", "8",
                         "--warmup", "2", "--max-points", "60", "--tsne-perplexity", "50"])
    assert result.exit_code == 0, result.output
    names = ["latents.json", "latents.md", "latents_embeddings.npz", "latents_pca.png", "latents_tsne.png"]
    assert sorted(p.name for p in out.iterdir()) == names
    data = json.loads((out / "latents.json").read_text())
    assert list(data["robots"]) == ["go1", "spot", "a1"]  # the cohort and its holdout
    assert [r["samples"] for r in data["robots"].values()] == [32, 32, 32]
    assert [r["held_out"] for r in data["robots"].values()] == [False, False, True]
    assert data["tsne"] == {"points": 60, "subsampled": True, "perplexity": pytest.approx(59 / 3), "requested_perplexity": 50.0,
                            "init": "pca"}
    for rep in ("h", "z", "hz"):
        row = data["representations"][rep]
        assert row["silhouette"] is None or -1.0 <= row["silhouette"] <= 1.0
        assert row["between_robot_variance_fraction"] is None or 0.0 <= row["between_robot_variance_fraction"] <= 1.0 + 1e-9
        assert 0.0 < sum(row["pca_explained_variance_ratio"]) <= 1.0 + 1e-6
    dims = data["latent_dims"]
    assert data["representations"]["hz"]["dim"] == dims["h"] + dims["z_groups"] * dims["z_classes"]
    with np.load(out / "latents_embeddings.npz") as npz:
        arrays = {key: npz[key] for key in npz.files}
    assert list(arrays["robot_ids"]) == ["go1", "spot", "a1"]
    assert np.bincount(arrays["robot"]).tolist() == [32, 32, 32]
    index = arrays["tsne_index"]
    assert len(index) == 60 and len(np.unique(index)) == 60 and index.max() < 96
    for rep in ("h", "z", "hz"):
        assert arrays[f"pca_{rep}"].shape == (96, 2) and arrays[f"tsne_{rep}"].shape == (60, 2)
        assert np.isfinite(arrays[f"tsne_{rep}"]).all()
    # one command per trajectory, held over its steps, inside the training ranges
    command = arrays["command"].reshape(12, 8, 3)
    assert np.array_equal(command, np.repeat(command[:, :1], 8, axis=1))
    assert np.abs(command).max() <= 1.0 and len(np.unique(command[:, 0, 0])) == 12
    assert (arrays["speed"] >= 0).all() and (arrays["yaw_rate"] >= 0).all()
    assert np.array_equal(arrays["step"].reshape(12, 8), np.tile(np.arange(8), (12, 1)))
    table = (out / "latents.md").read_text()
    assert "| [h, z] |" in table and "silhouette by robot" in table
    for name in ("latents_pca.png", "latents_tsne.png"):  # the figures come from the npz alone
        (out / name).unlink()
    assert [p.name for p in plot_embeddings(out / "latents_embeddings.npz", out)] == names[3:]
    assert (out / "latents_tsne.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trajectories", "0"], "must be positive"),
        (["--steps", "-1"], "must be positive"),
        (["--tsne-perplexity", "0"], "--tsne-perplexity must be positive"),
        (["--robots", "robodog"], "unknown robot 'robodog'"),
        ([], "needs a QWM checkpoint (this one is "),
    ],
)
def test_cli_latents_bad_input_is_one_line_exit_2(tmp_path, args, message):
    result = invoke_qwm(["study", "latents", WALKER, "-o", str(tmp_path / "o"), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_cli_latents_of_a_foreign_file_or_without_sklearn_is_one_line_exit_2(tmp_path, monkeypatch):
    bad = tmp_path / "x.safetensors"
    bad.write_text("not a checkpoint")
    result = invoke_qwm(["study", "latents", str(bad), "-o", str(tmp_path / "o")])
    assert result.exit_code == 2 and "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    monkeypatch.setitem(sys.modules, "sklearn", None)  # import sklearn raises ImportError
    result = invoke_qwm(["study", "latents", WALKER, "-o", str(tmp_path / "o")])
    assert result.exit_code == 2 and "pip install 'qwm-newton[analysis]'" in result.output
    assert len(result.output.strip().splitlines()) == 1
