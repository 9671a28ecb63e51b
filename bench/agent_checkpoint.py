"""An agent copy of a QWM checkpoint: the agent (world model, actor, critic, their optimisers and ARN) and the
run's metadata and counters, without the replay and the RNG states.

A QWM checkpoint holds its replay so that a run resumes where it stopped; at 256 envs the smoke preset's replay is
69 of its 91 MB. ``qwm eval``, ``qwm export``, ``bench/command_response.py`` and ``bench/imagined_returns.py`` read
only the agent, so this copy serves them at a quarter of the size: on the GPU machine a call returns 8 files of
16 MiB at most, and ``bench/gpu_run.sh qwm-bg-stop`` with ``CKPT_BACK=agent`` sends this copy back instead of the
whole checkpoint. Put in a run folder (its original name, ``ckpt_<env steps>.safetensors``), the copy also carries a
run on to another machine: ``qwm train --resume`` continues from its agent and counters with the replay prefilled
again (a note says so), which lets a GPU run outlive the machine it started on (a call carries 64 MiB at most).

    python bench/agent_checkpoint.py RUN/ckpt_69120.safetensors agent.safetensors
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import load_checkpoint, save_checkpoint


def agent_checkpoint(source: str | Path, out: str | Path) -> dict:
    """Write the agent copy of the QWM checkpoint ``source`` to ``out`` (atomically); return both sizes in bytes.
    A checkpoint of another algorithm, or one without an agent, raises :class:`QwmInputError`."""
    ckpt = load_checkpoint(source)
    if ckpt.algo != "qwm" or "agent" not in ckpt.state:
        raise QwmInputError(f"not a QWM checkpoint with an agent (algo {ckpt.algo!r})", path=str(source))
    if Path(out).resolve() == Path(source).resolve():
        raise QwmInputError("the agent copy would overwrite its source; name another file", path=str(out))
    written = save_checkpoint(out, dataclasses.replace(ckpt, state={"agent": ckpt.state["agent"]}))
    return {"source_bytes": Path(source).stat().st_size, "copy_bytes": written.stat().st_size}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    try:
        sizes = agent_checkpoint(args.checkpoint, args.out)
    except QwmInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps({"out": str(args.out), **sizes}))


if __name__ == "__main__":
    main()
