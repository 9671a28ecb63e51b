"""``qwm report`` (qwm_newton.eval.report) on a real mu-perturbation study of the committed walker, a hand-written
study of a kind the report does not know, a training run folder and a ``qwm eval --json`` file."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.report import build_report

WALKER = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors"

GENERIC_MD = """# Foo study: a kind nobody registered

Some words | with a pipe.

| robot | foo score |
| --- | --- |
| go1 | 0.125 |
| spot | 0.5 |

```text
# not a heading: inside a fence
```
"""


def _png(path: Path, colour: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1], color=colour)
    fig.savefig(path, format="png")
    plt.close(fig)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("report_inputs")
    # a real study, through the CLI, as small as it goes
    result = invoke_qwm(["study", "mu-perturbation", str(WALKER), "-o", str(root / "mu"), "--deltas", "0.1",
                         "--draws", "1", "--envs-per-draw", "1", "--steps", "10"])
    assert result.exit_code == 0, result.output
    # a study of a kind the report does not know: foo.json + foo.md + figures; other.png belongs to no study
    generic = root / "generic"
    generic.mkdir()
    (generic / "foo.json").write_text(json.dumps({"checkpoint": "runs/qwm_a/ckpt_4096.safetensors", "algo": "qwm",
                                                  "config": {"seed": 7}, "device": "cuda:3"}))
    (generic / "foo.md").write_text(GENERIC_MD)
    for name, colour in (("foo.png", "red"), ("foo_detail.png", "blue"), ("other.png", "green")):
        _png(generic / name, colour)
    # a training run folder: two checkpoints and the PPO runner's TensorBoard layout (events at the top)
    from torch.utils.tensorboard import SummaryWriter

    run = root / "run"
    run.mkdir()
    for steps in (100, 300):
        shutil.copyfile(WALKER, run / f"ckpt_{steps}.safetensors")
    writer = SummaryWriter(log_dir=str(run))
    for i in range(12):
        writer.add_scalar("by_env_steps/episode_length/go1", 100.0 + 80.0 * i, 1000 * (i + 1))
        writer.add_scalar("by_env_steps/episode_return/go1", 2.0 * i, 1000 * (i + 1))
        writer.add_scalar("episode_length/go1", 100.0 + 80.0 * i, i)  # the by-iteration copy, skipped by curves.py
    writer.close()
    # qwm eval --json output (the evaluation's own serialiser, with the run fields qwm eval passes it)
    from qwm_newton.eval.evaluate import RobotReport, reports_to_json

    reports = [RobotReport("go1", 4, 2, 812.5, 0.25, 0.0123, 0.31, 0.9, 0.8, []),
               RobotReport("a1", 4, 4, 55.0, 1.0, -0.002, 0.77, 0.2, 0.3, ["thigh_length"])]
    ckpt = SimpleNamespace(algo="pme-ppo", cohort=["go1"], holdout=["a1"])
    (root / "eval.json").write_text(reports_to_json(reports, ckpt, checkpoint="runs/pme/ckpt_64.safetensors", seed=5,
                                                           device="cpu", steps=50, num_envs=4, effort_scale=1.0, payload=0.0))
    return {"mu": root / "mu", "generic": generic, "run": run, "eval": root / "eval.json", "root": root}


@pytest.fixture(scope="module")
def report(inputs, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("report") / "out"
    order = [inputs[k] for k in ("mu", "generic", "run", "eval")]
    result = invoke_qwm(["report", *map(str, order), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"wrote {out / 'report.md'}"
    return out, (out / "report.md").read_text()


def _section(text: str, needle: str) -> str:
    """The ``## `` section of the page whose heading contains ``needle``."""
    parts = re.split(r"(?m)^(?=## )", text)
    return next(p for p in parts if p.startswith("## ") and needle in p.splitlines()[0])


def _provenance(section: str) -> str:
    return next(line for line in section.splitlines() if line.startswith("Provenance: "))


def test_every_input_table_row_is_on_the_page(inputs, report):
    _, text = report
    for study in (inputs["mu"] / "mu_perturbation.md", inputs["generic"] / "foo.md"):
        rows = [line for line in study.read_text().splitlines() if line.startswith("|")]
        assert rows and all(row in text for row in rows), study
    robots = _section(text, "Evaluation: pme-ppo")
    assert re.search(r"(?m)^\| go1 \| yes \| 4 \| 2 \| 812\.5 \| 0\.25 \| 0\.0123 \|", robots)
    assert re.search(r"(?m)^\| a1 \| no \| 4 \| 4 \| 55 \| 1 \| -0\.002 \|.*\| thigh_length \|$", robots)
    run = _section(text, "Training run")
    assert re.search(r"(?m)^\| go1 \| 12000 \| ", run)  # last env step of the curves
    assert "ckpt_100.safetensors, ckpt_300.safetensors" in run and "| env_steps | 16613376 |" in run


def test_every_linked_figure_is_copied_into_out_under_a_relative_link(inputs, report):
    out, text = report
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) == 4  # mu_perturbation.png, foo.png, foo_detail.png, the run's curves; eval: none
    for link in links:
        assert not link.startswith("/") and ":" not in link and ".." not in link
        assert (out / link).is_file() and (out / link).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    copied = {Path(link).name: out / link for link in links}
    assert copied["foo.png"].read_bytes() == (inputs["generic"] / "foo.png").read_bytes()
    assert copied["mu_perturbation.png"].read_bytes() == (inputs["mu"] / "mu_perturbation.png").read_bytes()
    assert "other.png" not in copied  # a PNG no study names is not the study's
    assert "curves.png" in copied and not list(out.rglob(".*"))  # no temporary file left behind


def test_each_provenance_line_names_checkpoint_algo_seeds_device_and_input(inputs, report):
    _, text = report
    mu = _provenance(_section(text, "mu perturbation"))
    study = json.loads((inputs["mu"] / "mu_perturbation.json").read_text())
    assert f"`{study['checkpoint']}` (algo specialist)" in mu
    assert f"seeds {study['config']['seed']};" in mu and f"device {study['device']};" in mu and f"input `{inputs['mu']}`" in mu
    foo = _provenance(_section(text, "foo.json"))
    assert "`runs/qwm_a/ckpt_4096.safetensors` (algo qwm)" in foo and "seeds 7;" in foo and "device cuda:3;" in foo
    run = _provenance(_section(text, "Training run"))
    assert f"`{inputs['run'] / 'ckpt_300.safetensors'}` (algo specialist)" in run  # the latest checkpoint
    assert "seeds 0;" in run and "device cuda:0;" in run  # from the checkpoint's run config
    ev = _provenance(_section(text, "Evaluation"))
    assert ev == f"Provenance: checkpoint `runs/pme/ckpt_64.safetensors` (algo pme-ppo); seeds 5; device cpu; input `{inputs['eval']}`."


def test_an_unknown_study_kind_is_included_verbatim_under_the_sections_heading(report):
    _, text = report
    foo = _section(text, "foo.json")
    assert foo.splitlines()[0].startswith("## 2. Study: foo (")
    for line in GENERIC_MD.splitlines():
        assert (f"##{line}" if line.startswith("# F") else line) in foo.splitlines(), line
    assert "### Foo study: a kind nobody registered" in foo  # its heading under the section's ##
    assert "# not a heading: inside a fence" in foo.splitlines()  # fenced lines untouched


def test_the_same_inputs_give_the_same_page_byte_for_byte(inputs, report, tmp_path):
    out, text = report
    again = build_report([inputs[k] for k in ("mu", "generic", "run", "eval")], tmp_path / "again")
    assert again.read_text() == text
    for png in out.rglob("*.png"):
        assert (tmp_path / "again" / png.relative_to(out)).read_bytes() == png.read_bytes(), png
    moved = build_report([inputs["eval"], inputs["mu"], inputs["mu"]], tmp_path / "moved")  # a repeat is dropped
    assert len(re.findall(r"(?m)^## ", moved.read_text())) == 2


def _one_line_error(args: list[str]) -> str:
    result = invoke_qwm(["report", *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output and lines[0].startswith("error: "), result.output
    return lines[0]


def test_bad_inputs_are_one_line_errors_with_exit_code_2(inputs, tmp_path):
    out = str(tmp_path / "out")
    assert "at least one" in _one_line_error(["-o", out])
    assert "no such file or folder" in _one_line_error([str(tmp_path / "missing"), "-o", out])
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("nothing here")
    assert "nothing to report" in _one_line_error([str(empty), "-o", out])
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "bar.json").write_text('{"study": "bar", ')
    (broken / "bar.md").write_text("| a |\n")
    assert str(broken / "bar.json") in _one_line_error([str(broken), "-o", out])
    (tmp_path / "plain.json").write_text("[1, 2]")
    assert "neither a study JSON nor qwm eval" in _one_line_error([str(tmp_path / "plain.json"), "-o", out])
    assert not Path(out).exists()  # nothing written by a refused report


def test_a_report_never_writes_into_its_own_inputs(inputs, tmp_path):
    before = sorted(p.name for p in inputs["generic"].iterdir())
    assert "is, or lies inside, this input" in _one_line_error([str(inputs["generic"]), "-o", str(inputs["generic"])])
    assert "is, or lies inside, this input" in _one_line_error([str(inputs["mu"]), str(inputs["generic"]), "-o",
                                                                str(inputs["generic"] / "report")])
    assert sorted(p.name for p in inputs["generic"].iterdir()) == before
    inside_figures = tmp_path / "r" / "figures" / "01_x"  # a report's figure folder is rewritten by the next report
    inside_figures.mkdir(parents=True)
    with pytest.raises(QwmInputError, match="report's own output"):
        build_report([inside_figures], tmp_path / "r")


def test_a_study_only_report_imports_no_torch(inputs, tmp_path):
    code = (f"from qwm_newton.eval.report import build_report\nbuild_report([{str(inputs['generic'])!r}, {str(inputs['eval'])!r}], "
            f"{str(tmp_path / 'light')!r})\nimport sys\nassert 'torch' not in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_provenance_reads_the_zero_shot_and_latents_layouts_and_says_what_is_missing():
    from qwm_newton.eval.report import provenance

    zero_shot = {"study": "zero_shot", "config": {"seeds": [0, 1, 2]}, "device": "cuda:0", "checkpoints": [
        {"label": "qwm", "path": "a/ckpt_9.safetensors", "algo": "qwm", "role": "method"},
        {"label": "spec", "path": "b/spec.safetensors", "algo": "specialist", "role": "reference"}]}
    assert provenance(zero_shot, "zs") == ("Provenance: checkpoints `a/ckpt_9.safetensors` (algo qwm), `b/spec.safetensors` "
                                           "(algo specialist, reference); seeds 0, 1, 2; device cuda:0; input `zs`.")
    latents = {"checkpoint": "c.safetensors", "algo": "qwm", "config": {"seed": 3}, "device": "cpu",
               "seeds": {"env": 3, "commands": "numpy default_rng(...)", "pca_random_state": 3}}
    assert "seeds env 3, pca_random_state 3;" in provenance(latents, "lat")
    assert provenance({}, "x") == "Provenance: checkpoint not recorded; seeds not recorded; device not recorded; input `x`."
