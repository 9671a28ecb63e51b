"""``qwm report``: one Markdown page from a set of study folders, training runs and ``qwm eval --json`` files.

Each input is one of:

* a study folder (``qwm study <name> ... -o DIR``): every ``<name>.json`` that names its study (a ``study`` key)
  or has a sibling ``<name>.md`` is a section: that table, verbatim but for its headings (moved two levels down,
  under the section's), and its figures ``<name>.png`` and ``<name>_*.png``. A study this module does not know is
  reported the same way, so a new study needs no change here. A JSON shaped like ``qwm eval --json`` output
  (an ``algo`` and a ``robots`` list) in the folder is tabulated as below;
* a training run folder (``qwm train --out RUN``): ``ckpt_<steps>.safetensors`` and/or TensorBoard event files
  (at its top or in ``tb/``): the latest checkpoint's metadata and, where the logs hold per-robot episode
  scalars, the learning curves (:mod:`qwm_newton.eval.curves`) drawn into the report and their final numbers;
* a single JSON file: ``qwm eval --json`` output (one row per robot), or a study JSON.

The report folder ``OUT`` gets ``report.md`` and a copy of every figure it links, under ``OUT/figures/`` (links
relative, so the folder can be moved). Every section starts with a provenance line: the checkpoint path(s) and
algorithm, the seeds, the device and the input, each read from the input ("not recorded" where it holds none).
Sections follow the inputs' order, a folder's studies sorted by file name, so the same inputs give the same
page byte for byte. Files are written atomically; an ``OUT`` that is, or lies inside, an input is refused.
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from qwm_newton.errors import QwmInputError

KNOWN_STUDIES: dict[str, str] = {
    "mu_perturbation": "mu perturbation",
    "zero_shot": "zero-shot transfer",
    "latents": "latent analysis",
    "open_loop": "open-loop prediction",
    "unmodeled_dynamics": "unmodeled dynamics",
}
"""Titles of the studies of :mod:`qwm_newton.eval.studies`; any other kind is titled by its name."""

NOT_RECORDED = "not recorded"
REPORT_NAME = "report.md"
FIGURES = "figures"

_EVENTS = "events.out.tfevents.*"


@dataclass
class Section:
    """One part of the page: a title, its provenance, Markdown body lines and the figures it links."""

    title: str
    provenance: str
    body: list[str] = field(default_factory=list)
    figures: list[tuple[Path, str]] = field(default_factory=list)
    """(source PNG, name in the section's figure folder); a source None is drawn by ``draw``."""
    draw: Callable[[Path], object] | None = None
    """For a run: draws its curves figure into the PNG path it is given."""


# ----------------------------------------------------------------------------- reading inputs


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise QwmInputError(f"cannot read ({exc.strerror or exc})", path=str(path)) from None
    except (UnicodeDecodeError, ValueError) as exc:
        reason = f"line {exc.lineno}" if isinstance(exc, json.JSONDecodeError) else "not text"
        raise QwmInputError(f"not valid JSON ({reason})", path=str(path)) from None


def _is_eval_json(data) -> bool:
    return (isinstance(data, dict) and "algo" in data and isinstance(data.get("robots"), list)
            and all(isinstance(r, dict) and "robot" in r for r in data["robots"]))


def _study_kind(path: Path, data) -> str | None:
    if not isinstance(data, dict):
        return None
    if isinstance(data.get("study"), str) and data["study"]:
        return data["study"]
    if path.with_suffix(".md").is_file():
        return path.stem
    return None


def _checkpoint_meta(path: Path) -> dict:
    """The JSON metadata of a qwm-newton checkpoint, read from the safetensors header alone (no tensors)."""
    try:
        with open(path, "rb") as fh:
            (size,) = struct.unpack("<Q", fh.read(8))
            if size > 100_000_000:
                raise ValueError("header too large")
            meta = json.loads(fh.read(size)).get("__metadata__") or {}
    except OSError as exc:
        raise QwmInputError(f"cannot read the checkpoint ({exc.strerror or exc})", path=str(path)) from None
    except (struct.error, ValueError, UnicodeDecodeError, AttributeError):
        raise QwmInputError("not a readable checkpoint (bad safetensors header)", path=str(path)) from None
    if meta.get("format") != "qwm-newton-checkpoint":
        raise QwmInputError("not a qwm-newton checkpoint (foreign safetensors file)", path=str(path))
    out = {"algo": meta.get("algo")}
    for key in ("cohort", "holdout", "config", "counters"):
        try:
            out[key] = json.loads(meta.get(key, "null"))
        except ValueError:
            raise QwmInputError(f"checkpoint metadata '{key}' is malformed", path=str(path)) from None
    return out


def _run_checkpoints(folder: Path) -> list[Path]:
    steps = {p: p.stem.rsplit("_", 1)[-1] for p in folder.glob("ckpt_*.safetensors") if not p.name.startswith(".")}
    return sorted((p for p, s in steps.items() if s.isdigit()), key=lambda p: int(steps[p]))


def _run_events(folder: Path) -> list[Path]:
    return sorted([*folder.glob(_EVENTS), *folder.glob(f"tb/{_EVENTS}")])


# ----------------------------------------------------------------------------- provenance


def _fmt_value(value) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _dig(data, *keys):
    for key in keys:
        if not isinstance(data, dict) or key not in data:
            return None
        data = data[key]
    return data


def _first(data, *paths):
    for path in paths:
        value = _dig(data, *path)
        if value is not None and value != [] and value != {}:
            return value
    return None


def _seeds_text(data) -> str:
    seeds = _first(data, ("seeds",), ("config", "seeds"), ("config", "seed"), ("seed",), ("run", "seed"),
                   ("config", "train", "seed"))
    if seeds is None:
        return NOT_RECORDED
    if isinstance(seeds, dict):  # named seeds (the latents study): keep the numbers
        named = [f"{k} {_fmt_value(v)}" for k, v in seeds.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        return ", ".join(named) or NOT_RECORDED
    if isinstance(seeds, list):
        return ", ".join(_fmt_value(s) for s in seeds)
    return _fmt_value(seeds)


def _checkpoints_text(data) -> str:
    """``path (algo)`` of every checkpoint the JSON names: ``checkpoint`` (with ``algo``) or ``checkpoints``
    (paths, or entries with ``path``, ``algo`` and ``role``)."""
    algo = data.get("algo") if isinstance(data, dict) else None
    entries = []
    single = _first(data, ("checkpoint",), ("config", "checkpoint"), ("run", "checkpoint"))
    if isinstance(single, str):
        entries.append((single, algo if isinstance(algo, str) else None, None))
    many = _first(data, ("checkpoints",), ("config", "checkpoints"))
    for entry in many if isinstance(many, list) else []:
        if isinstance(entry, str):
            entries.append((entry, None, None))
        elif isinstance(entry, dict) and isinstance(entry.get("path"), str):
            role = entry.get("role")
            entries.append((entry["path"], entry.get("algo"), role if isinstance(role, str) and role != "method" else None))
    if not entries:
        return f"checkpoint {NOT_RECORDED}" + (f" (algo {algo})" if isinstance(algo, str) else "")
    parts = []
    for path, kind, role in entries:
        notes = [f"algo {kind}" if isinstance(kind, str) else f"algo {NOT_RECORDED}"] + ([role] if role else [])
        parts.append(f"`{path}` ({', '.join(notes)})")
    return ("checkpoint " if len(parts) == 1 else "checkpoints ") + ", ".join(parts)


def _device_text(data) -> str:
    device = _first(data, ("device",), ("config", "device"), ("run", "device"), ("config", "train", "device"))
    return _fmt_value(device) if device is not None else NOT_RECORDED


def provenance(data, source: str) -> str:
    """The provenance line of a section: checkpoint(s) and algorithm, seeds, device and the input it came from."""
    return (f"Provenance: {_checkpoints_text(data)}; seeds {_seeds_text(data)}; device {_device_text(data)}; "
            f"input `{source}`.")


# ----------------------------------------------------------------------------- sections


def _demote(lines: list[str], levels: int = 2) -> list[str]:
    """Markdown lines with every ATX heading outside code fences moved ``levels`` down (``#`` -> ``###``, at
    most ``######``)."""
    out, fenced = [], False
    for line in lines:
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
        elif not fenced and (m := re.match(r"(#{1,6})(\s|$)", line)):
            line = "#" * min(len(m.group(1)) + levels, 6) + line[len(m.group(1)):]
        out.append(line)
    return out


def _cell(value) -> str:
    if isinstance(value, list):
        value = ", ".join(_fmt_value(v) for v in value) or "-"
    elif isinstance(value, dict):
        value = json.dumps(value, sort_keys=True)
    else:
        value = _fmt_value(value)
    return value.replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |",
            *("| " + " | ".join(_cell(v) for v in row) + " |" for row in rows)]


def _study_figures(folder: Path, stem: str, stems: list[str]) -> list[Path]:
    """``<stem>.png`` and ``<stem>_*.png`` in ``folder``, each PNG given to the longest study name it matches."""
    def owner(png: Path) -> str | None:
        matching = [s for s in stems if png.stem == s or png.stem.startswith(f"{s}_")]
        return max(matching, key=len) if matching else None

    return sorted(p for p in folder.glob("*.png") if not p.name.startswith(".") and owner(p) == stem)


def _study_section(path: Path, data: dict, kind: str, source: str, stems: list[str]) -> Section:
    title = KNOWN_STUDIES.get(kind, kind.replace("_", " "))
    section = Section(f"Study: {title} (`{path}`)", provenance(data, source))
    table = path.with_suffix(".md")
    if table.is_file():
        try:
            section.body = _demote(table.read_text().rstrip("\n").splitlines())
        except (OSError, UnicodeDecodeError) as exc:
            raise QwmInputError(f"cannot read the study's table ({getattr(exc, 'strerror', None) or exc})", path=str(table)) from None
    else:
        section.body = [f"No table: `{table.name}` is missing beside `{path.name}`."]
    section.figures = [(png, png.name) for png in _study_figures(path.parent, path.stem, stems)]
    return section


def _eval_section(path: Path, data: dict, source: str) -> Section:
    cohort = data.get("cohort") if isinstance(data.get("cohort"), list) else []
    section = Section(f"Evaluation: {data['algo']} (`{path}`)", provenance(data, source))
    run = data.get("run") if isinstance(data.get("run"), dict) else {}
    lines = [f"Trained on {', '.join(map(str, cohort)) or NOT_RECORDED}"
             + (f"; held out {', '.join(map(str, data['holdout']))}" if data.get("holdout") else "") + "."]
    if run:
        lines[0] += " Run: " + ", ".join(f"{k} {_fmt_value(v)}" for k, v in run.items()) + "."
    columns: list[str] = []
    for robot in data["robots"]:
        columns += [k for k in robot if k not in columns]
    rows = []
    for robot in data["robots"]:
        seen = "yes" if robot["robot"] in cohort else "no" if cohort else NOT_RECORDED
        rows.append([robot["robot"], seen, *(robot.get(k, "") for k in columns if k != "robot")])
    section.body = [*lines, "", *_table(["robot", "seen in training", *(k for k in columns if k != "robot")], rows)]
    return section


def _run_section(folder: Path, source: str) -> Section | None:
    from qwm_newton.eval import curves

    ckpts, events = _run_checkpoints(folder), _run_events(folder)
    if not ckpts and not events:
        return None
    meta = _checkpoint_meta(ckpts[-1]) if ckpts else {}
    config = meta.get("config") if isinstance(meta.get("config"), dict) else {}
    prov = {"checkpoint": str(ckpts[-1]) if ckpts else None, "algo": meta.get("algo"), "config": config}
    section = Section(f"Training run: `{folder}`", provenance(prov, source))
    lines = []
    if ckpts:
        counters = meta.get("counters") if isinstance(meta.get("counters"), dict) else {}
        lines += [f"{len(ckpts)} checkpoint{'s' if len(ckpts) > 1 else ''} ({', '.join(p.name for p in ckpts)}); "
                  "the latest:", ""]
        facts = [["algo", meta.get("algo")], ["cohort", meta.get("cohort")], ["holdout", meta.get("holdout") or "-"]]
        facts += [[k, v] for k, v in counters.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        lines += _table(["", "latest checkpoint"], [[k, NOT_RECORDED if v is None else v] for k, v in facts])
    else:
        lines.append("No checkpoint (`ckpt_<steps>.safetensors`) in the folder.")
    try:
        found = curves.read_curves(folder) if events else None
    except QwmInputError as exc:
        lines += ["", f"No learning curves: {str(exc).removeprefix(f'{folder}: ')}."]
        found = None
    if found is not None:
        summary = curves.summarize(found)

        def when(mark):
            return "-" if mark is None else f"{mark['env_step']} steps, {mark['wall_s']:.0f} s"

        rows = [[robot, s["last_env_step"], s["final_episode_length"], NOT_RECORDED if s["final_return"] is None else s["final_return"],
                 when(s["first_over_900"]), when(s["return_at_90pct_of_final"])] for robot, s in sorted(summary.items())]
        lines += ["", "Learning curves (TensorBoard): final = mean of the last 10 log points.", "",
                  *_table(["robot", "last env step", "final episode length", "final return", "length first stayed > 900",
                           "return first stayed at 90 % of final"], rows)]
        section.figures = [(None, "run/curves.png")]
        section.draw = lambda png: curves.plot_curves(found, png, f"{folder.resolve().name}: learning curves")
    elif not ckpts:
        return None  # event files without episode scalars and no checkpoint: nothing to report
    section.body = lines
    return section


def _folder_sections(folder: Path, source: str) -> list[Section]:
    jsons = sorted(p for p in folder.glob("*.json") if not p.name.startswith(".") and p.is_file())
    loaded = [(p, data, _study_kind(p, data)) for p in jsons for data in [_read_json(p)]]
    stems = [p.stem for p, _, kind in loaded if kind is not None]
    sections = []
    for path, data, kind in loaded:
        if kind is not None:
            sections.append(_study_section(path, data, kind, source, stems))
        elif _is_eval_json(data):
            sections.append(_eval_section(path, data, source))
    run = _run_section(folder, source)
    if run is not None:
        sections.append(run)
    if not sections:
        raise QwmInputError("nothing to report: no study JSON (<name>.json with a study key or a <name>.md), "
                            "qwm eval JSON, checkpoint or TensorBoard events", path=source)
    return sections


def _file_sections(path: Path, source: str) -> list[Section]:
    if path.suffix.lower() != ".json":
        raise QwmInputError("not a folder or a JSON file", path=source)
    data = _read_json(path)
    kind = _study_kind(path, data)
    if kind is not None:
        return [_study_section(path, data, kind, source, [path.stem])]
    if _is_eval_json(data):
        return [_eval_section(path, data, source)]
    raise QwmInputError("neither a study JSON nor qwm eval --json output (an algo and a robots list)", path=source)


# ----------------------------------------------------------------------------- the page


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "input"


def _check_paths(inputs: list[Path], out: Path) -> list[Path]:
    if not inputs:
        raise QwmInputError("give at least one study folder, training run folder or qwm eval JSON file")
    if out.exists() and not out.is_dir():
        raise QwmInputError("is not a folder; -o names the report's folder", path=str(out))
    out_r = out.resolve()
    unique, seen = [], set()
    for path in inputs:
        if not path.exists():
            raise QwmInputError("no such file or folder", path=str(path))
        resolved = path.resolve()
        if out_r == resolved or resolved in out_r.parents:
            raise QwmInputError(f"the report folder {out} is, or lies inside, this input: choose another -o", path=str(path))
        if (out_r / FIGURES) in resolved.parents or resolved == out_r / REPORT_NAME:
            raise QwmInputError(f"this input lies in the report's own output ({out}): choose another -o", path=str(path))
        if resolved not in seen:
            seen.add(resolved)
            unique.append(path)
    return unique


def build_report(inputs, out: str | Path, title: str = "Report") -> Path:
    """Write ``out/report.md`` and its figures from ``inputs`` (study folders, training run folders, ``qwm eval
    --json`` files; module docstring); returns the page's path. Bad input raises a one-line :class:`QwmInputError`
    before anything is written."""
    import shutil

    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    inputs = _check_paths([Path(p) for p in inputs], out)
    groups = []
    for k, path in enumerate(inputs, start=1):
        source = str(path)
        sections = _folder_sections(path, source) if path.is_dir() else _file_sections(path, source)
        groups.append((f"{k:02d}_{_slug(path.resolve().stem if path.is_file() else path.resolve().name)}", source, sections))

    lines = [f"# {title}", "", f"Built by `qwm report` from {len(inputs)} input{'s' if len(inputs) > 1 else ''}. "
             "Each section's provenance line names the checkpoint(s), seeds and device behind its numbers, as its "
             f"input recorded them (\"{NOT_RECORDED}\" where it holds none).", ""]
    numbered = [(folder, section) for folder, _, sections in groups for section in sections]
    for n, (_, section) in enumerate(numbered, start=1):
        lines.append(f"{n}. {section.title}")
    to_copy: list[tuple[Path | None, Path, Section]] = []
    for n, (folder, section) in enumerate(numbered, start=1):
        lines += ["", f"## {n}. {section.title}", "", section.provenance, "", *section.body]
        for src, name in section.figures:
            rel = f"{FIGURES}/{folder}/{name}"
            to_copy.append((src, out / rel, section))
            lines += ["", f"![{Path(name).name}]({quote(rel)})"]
    # figures first, the page last: a page on disk links only figures that are there
    for src, dst, section in to_copy:
        if src is None:
            with atomic_output(dst, "figure", dst.with_name(f".{dst.stem}.tmp.png")) as tmp:
                section.draw(tmp)
        else:
            with atomic_output(dst, "figure", dst.with_name(f".{dst.name}.tmp")) as tmp:
                shutil.copyfile(src, tmp)
    return atomic_write_text(out / REPORT_NAME, "\n".join(lines) + "\n", "report")
