"""``qwm inspect-mu``: show a robot's morphology vector (with its control facts in the scene: action scale, gains,
gait shape), or the whole cohort's with LOO z-scores."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

import typer

from qwm_newton.cli.app import app, fail, handles_input_errors


def _json_number(x: float) -> float | str:
    """Finite floats as numbers; inf/NaN as strings, so the output is strict JSON."""
    return float(x) if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))


def _fmt(x: float, digits: int = 4) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else str(x)


def _feature_rows(raw, normalizer) -> list[dict]:
    from qwm_newton.morphology import FEATURES

    mu, out = normalizer.transform(raw)
    values = raw.as_array()
    return [
        {
            "name": spec.name,
            "group": spec.group,
            "unit": spec.unit,
            "raw": float(values[i]),
            "mu": float(mu[i]),
            "out_of_range": bool(out[i]),
        }
        for i, spec in enumerate(FEATURES)
    ]


def _normalizer_json(normalizer, source: str) -> dict:
    return {"source": source, "cohort": list(normalizer.robots)}


def _control_table(gains):
    """The robot's control facts in the scene besides mu (what an exported policy's ``gait_shape`` input is fed):
    the gait shape per leg and joint kind, with the action scale and stance-gain factor in the caption."""
    from rich.table import Table

    from qwm_newton.robots.template import JOINT_KINDS, LEG_NAMES

    table = Table(title="gait shape in the scene (gain on the trot generator's pattern, per joint)",
                  caption=f"{gains.action_scale:.4f} rad per action unit; stage gains x {gains.gain_scale:g}")
    table.add_column("leg")
    for kind in JOINT_KINDS:
        table.add_column(kind, justify="right")
    shape = gains.gait_shape.reshape(len(LEG_NAMES), len(JOINT_KINDS))
    for leg, row in zip(LEG_NAMES, shape, strict=True):
        table.add_row(leg, *(f"{v:+.3f}" for v in row))
    return table


def _show_robot(stage_file: Path, stage, raw, normalizer, source: str, as_json: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    from qwm_newton.sim.scene import control_gains, load_robot

    rows = _feature_rows(raw, normalizer)
    gains = control_gains(load_robot(stage_file))  # through Newton's importer, as the scene reads it
    if as_json:
        doc = {
            "path": str(stage_file),
            "robot_id": stage.robot_id,
            "normalizer": _normalizer_json(normalizer, source),
            "features": rows,
            "control": gains.as_json(),
        }
        typer.echo(json.dumps(doc, indent=2, allow_nan=False))
        return
    table = Table(title=f"mu of {stage.robot_id} ({stage_file})", caption=f"normalised against {source}")
    for col, justify in (("group", "left"), ("feature", "left"), ("raw", "right"), ("unit", "left"),
                         ("mu", "right"), ("flag", "left")):
        table.add_column(col, justify=justify)
    for r in rows:
        table.add_row(r["group"], r["name"], _fmt(r["raw"]), r["unit"], _fmt(r["mu"], 3),
                      "OUT OF RANGE" if r["out_of_range"] else "")
    console = Console()
    console.print(table)
    console.print(_control_table(gains))


def _fitting(robots: list[str], width: int, fixed: int) -> list[list[str]]:
    """``robots`` in groups whose columns (about 10 characters each, beside ``fixed`` ones) fit ``width``."""
    per = max(1, (width - fixed - 4) // max(10, max(len(r) for r in robots) + 2))
    return [robots[i : i + per] for i in range(0, len(robots), per)]


def _show_cohort(normalizer, source: str, as_json: bool) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from qwm_newton.morphology import FEATURES, cohort_features, leave_one_out_zscores

    feats = cohort_features()
    loo = leave_one_out_zscores(feats)
    if as_json:
        doc = {
            "normalizer": _normalizer_json(normalizer, source),
            "robots": {r: {"features": _feature_rows(f, normalizer)} for r, f in feats.items()},
            "loo": {
                "features": list(loo.features),
                "threshold": loo.threshold,
                "std": "sample (ddof=1) over the other robots",
                "z": {r: {k: _json_number(v) for k, v in loo.z_of(r).items()} for r in loo.robots},
                "summary": {
                    s.robot_id: {
                        "mean_abs_z": _json_number(s.mean_abs_z),
                        "max_abs_z": _json_number(s.max_abs_z),
                        "worst_feature": s.worst_feature,
                        "n_above_threshold": s.n_above,
                    }
                    for s in loo.summaries
                },
            },
        }
        typer.echo(json.dumps(doc, indent=2, allow_nan=False))
        return

    console = Console()
    robots = list(feats)
    mus = {r: normalizer.transform(f) for r, f in feats.items()}
    name_width = max(len(spec.name) for spec in FEATURES)
    # as many robot columns per table as the terminal holds (80 columns: two tables), nothing cut
    for part, group in enumerate(_fitting(robots, console.width, name_width + 8)):
        table = Table(title="mu_raw (mu) of the cohort" + (" (continued)" if part else ""), box=box.SIMPLE_HEAD,
                      caption=f"mu normalised against {source}; * = outside [-1, 1]" if group[-1] == robots[-1] else None)
        table.add_column("feature", no_wrap=True)
        table.add_column("unit", no_wrap=True)
        for r in group:
            table.add_column(r, justify="right", no_wrap=True, min_width=max(len(r), 8))
        for i, spec in enumerate(FEATURES):
            cells = []
            for r in group:
                mu, out = mus[r]
                cells.append(f"{_fmt(feats[r].as_array()[i])}\n({_fmt(mu[i], 2)}{'*' if out[i] else ''})")
            table.add_row(spec.name, spec.unit, *cells)
        console.print(table)

    for part, group in enumerate(_fitting(list(loo.robots), console.width, name_width)):
        ztable = Table(title="leave-one-out z-scores (reference: the other robots, sample std)" + (" (continued)" if part else ""),
                       box=box.SIMPLE_HEAD)
        ztable.add_column("feature", no_wrap=True)
        for r in group:
            ztable.add_column(r, justify="right", no_wrap=True, min_width=max(len(r), 6))
        for j, f in enumerate(loo.features):
            ztable.add_row(f, *(_fmt(loo.z[loo.robots.index(r), j], 2) for r in group))
        console.print(ztable)

    summary = Table(title=f"leave-one-out summary (|z| > {loo.threshold:g} counted)")
    for col in ("robot", "mean |z|", "max |z|", "worst feature", f"n |z|>{loo.threshold:g}"):
        summary.add_column(col, justify="left" if col in ("robot", "worst feature") else "right")
    for s in loo.summaries:
        summary.add_row(s.robot_id, _fmt(s.mean_abs_z, 2), _fmt(s.max_abs_z, 2), s.worst_feature, str(s.n_above))
    console.print(summary)


def load_normalizer(path: Path):
    """``(normalizer, what it is)`` from a normalizer JSON, a checkpoint (.safetensors) or an exported
    TorchScript policy (.pt: its ``qwm.json`` extra file, read from the archive without loading it)."""
    import json
    import zipfile

    from qwm_newton.errors import QwmInputError
    from qwm_newton.morphology import MorphologyNormalizer

    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from qwm_newton.learning.checkpoint import load_checkpoint

        ckpt = load_checkpoint(path)
        normalizer = MorphologyNormalizer.from_dict(ckpt.mu_normalizer, path=str(path))
        return normalizer, f"the training cohort of checkpoint {path} ({', '.join(normalizer.robots)})"
    if suffix == ".pt":
        try:
            with zipfile.ZipFile(path) as archive:
                name = next((n for n in archive.namelist() if n.endswith("/extra/qwm.json")), None)
                if name is None:
                    raise QwmInputError("not a qwm export: the TorchScript file has no qwm.json", path=str(path))
                meta = json.loads(archive.read(name))
        except (OSError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise QwmInputError(f"not a qwm export ({exc.__class__.__name__})", path=str(path)) from None
        normalizer = MorphologyNormalizer.from_dict(meta.get("mu_normalizer") or {}, path=str(path))
        return normalizer, f"the training cohort of exported policy {path} ({', '.join(normalizer.robots)})"
    normalizer = MorphologyNormalizer.load(path)
    return normalizer, f"{path} ({', '.join(normalizer.robots)})"


@app.command("inspect-mu")
@handles_input_errors
def inspect_mu(
    stage: Optional[Path] = typer.Argument(None, help="Robot stage (.usda) in the canonical template."),
    cohort: bool = typer.Option(False, "--cohort", help="Show all eight shipped robots and their LOO z-scores."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    normalizer_file: Optional[Path] = typer.Option(
        None, "--normalizer", help="Normalise with this normalizer instead of the default cohort's: a saved JSON, a "
        "checkpoint (.safetensors) or an exported policy (.pt), whose training cohort's normalizer it reads."
    ),
) -> None:
    """Print the Physical Morphology Encoder's mu_raw and normalised mu (for one robot also its gait shape and gains in the scene)."""
    from qwm_newton.morphology import compute_mu_raw, default_cohort_normalizer
    from qwm_newton.robots.stage import read_robot_stage

    if cohort and stage is not None:
        fail("give either a stage or --cohort, not both")
    if not cohort and stage is None:
        fail("give a robot stage (.usda) or --cohort")
    robot = raw = None
    if stage is not None:  # the user's file is checked before anything else is read
        robot = read_robot_stage(stage)
        raw = compute_mu_raw(robot)
    if normalizer_file is not None:
        normalizer, source = load_normalizer(normalizer_file)
    else:
        normalizer = default_cohort_normalizer()
        source = "the default cohort (" + ", ".join(normalizer.robots) + ")"
    if cohort:
        _show_cohort(normalizer, source, as_json)
    else:
        _show_robot(stage, robot, raw, normalizer, source, as_json)
