"""``qwm play``: an exported policy (``qwm export``, TorchScript or ONNX) in closed loop, sim-to-sim.

The same file runs in two engines on the same command schedule, and the report says per segment how well it
tracked and whether it fell, so that a policy that walks in one engine and falls in the other shows:

* ``mujoco``: MuJoCo's C engine (the ``mujoco`` package) on the robot's original description, MJCF or URDF
  (:mod:`qwm_newton.eval.mujoco_robot`), the recipe robotics groups use before hardware (unitree_rl_gym's
  ``deploy_mujoco``): the exported PD law applied here at every physics step;
* ``newton``: the project's own scene (:class:`qwm_newton.sim.env.HeteroLocomotionEnv`, one robot, no observation
  noise, no randomisation, the env's own PD), driven by the exported file, not the checkpoint.

Everything a closed loop needs comes from the file's ``qwm.json`` (:func:`qwm_newton.eval.export.policy_metadata`):
per robot the action scale, default pose, PD gains, torque limits and DC-motor curve, the spawn height, the
description's joint names, mu (normalised by the training cohort's normaliser), and the timing (physics dt
0.005 s, 4 physics steps per control step: 50 Hz). A file exported before those facts were recorded falls back
to the shipped stage of a cohort robot for them.

Per control step (both engines): the 48-dim observation exactly as the env builds it
(:data:`qwm_newton.sim.observation.OBS_GROUPS`: base linear velocity of the base's centre of mass and angular
velocity in the base frame, projected gravity, the command, joint positions minus the default pose, joint
velocities, the previous action; no noise, no scaling), the policy's action, the joint target
``default_joint_pos + action_scale * action``, then 4 physics steps each with
``torque = clip(stiffness * (target - q) - damping * qd)`` (:func:`pd_torque`).

Falls (:data:`FALL_RULE`): the trunk tilts more than 1 rad from upright (the env's ``max_tilt``), a collider of
the trunk touches the ground (the env's base-contact termination), or the base frame drops below half the
robot's touchdown height (the base height at which the feet touch the ground in the default pose). A fall
resets the robot to the start (upright at the training's spawn height, default pose, at rest; the policy's
recurrent state restarts) and the run goes on, so a segment can count several falls.
"""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.gait_shape import gait_shape
from qwm_newton.sim.observation import OBS_GROUPS, obs_channels

ENGINES: tuple[str, ...] = ("mujoco", "newton")
VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".gif")
POLICY_SUFFIXES: dict[str, str] = {".pt": "torchscript", ".onnx": "onnx"}

MAX_TILT = 1.0
"""A fall: the trunk tilts more than this from upright (rad; ``EnvConfig.max_tilt``)."""
FALL_HEIGHT_FRACTION = 0.5
"""A fall: the base frame's height drops below this fraction of the robot's touchdown height."""
FALL_RULE = (
    f"tilt > {MAX_TILT:g} rad, or a trunk collider touches the ground, or base height < "
    f"{FALL_HEIGHT_FRACTION:g} x touchdown height; the robot then restarts from its spawn pose"
)
"""The fall rule the report states (module docstring)."""

DEFAULT_TIMING = {"physics_dt": 0.005, "decimation": 4}
"""The training scene's timing (``SceneConfig``), for files exported before the metadata recorded it."""


# ----------------------------------------------------------------------------- the command schedule


@dataclass(frozen=True)
class Segment:
    """A constant velocity command from ``start`` (s) until the next segment or the end of the run."""

    start: float
    vx: float
    vy: float
    yaw: float

    @property
    def command(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.yaw)


def _finite(value, what: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise QwmInputError(f"{what}: '{value}' is not a number") from None
    if not math.isfinite(number):
        raise QwmInputError(f"{what}: '{value}' is not a finite number")
    return number


def parse_command(text: str) -> tuple[float, float, float]:
    """``"vx,vy,yaw"`` (m/s, m/s, rad/s) -> a tuple; anything else is a one-line :class:`QwmInputError`."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 3 or not all(parts):
        raise QwmInputError(f"--command '{text}': expected three numbers vx,vy,yaw (m/s, m/s, rad/s), e.g. 0.5,0,0")
    return tuple(_finite(p, f"--command '{text}'") for p in parts)  # type: ignore[return-value]


def _segments_from_rows(rows: list[dict], path: str) -> list[Segment]:
    segments = []
    for k, row in enumerate(rows):
        if not isinstance(row, dict):
            raise QwmInputError(f"segment {k + 1}: expected an object with start, vx, vy, yaw", path=path)
        missing = [key for key in ("start", "vx", "vy", "yaw") if key not in row]
        if missing:
            raise QwmInputError(f"segment {k + 1}: missing {', '.join(missing)} (each needs start, vx, vy, yaw)", path=path)
        values = [_finite(row[key], f"{path}: segment {k + 1} {key}") for key in ("start", "vx", "vy", "yaw")]
        segments.append(Segment(*values))
    if not segments:
        raise QwmInputError("no command segments", path=path)
    if segments[0].start != 0.0:
        raise QwmInputError(f"the first segment must start at 0 s (it starts at {segments[0].start:g} s)", path=path)
    for a, b in zip(segments, segments[1:]):
        if b.start <= a.start:
            raise QwmInputError(f"segment starts must increase ({a.start:g} s, then {b.start:g} s)", path=path)
    return segments


def load_commands(path: str | Path) -> list[Segment]:
    """Timed command segments from a JSON or CSV file.

    JSON: a list of ``{"start": s, "vx": .., "vy": .., "yaw": ..}`` (or ``{"segments": [...]}``); CSV: a
    header ``start,vx,vy,yaw`` and one row per segment. Starts in seconds, the first at 0, increasing; each
    command holds until the next start (the last until the end of the run).
    """
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise QwmInputError("command file not found", path=where) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise QwmInputError(f"cannot read the command file ({exc})", path=where) from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise QwmInputError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=where) from None
        if isinstance(data, dict):
            data = data.get("segments")
        if not isinstance(data, list):
            raise QwmInputError("expected a list of segments (or an object with 'segments')", path=where)
        return _segments_from_rows(data, where)
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        header = [h.strip() for h in (reader.fieldnames or [])]
        if set(header) != {"start", "vx", "vy", "yaw"}:
            raise QwmInputError(f"CSV header must be start,vx,vy,yaw (got {','.join(header) or 'nothing'})", path=where)
        rows = [{k.strip(): v for k, v in row.items()} for row in reader if any((v or "").strip() for v in row.values())]
        return _segments_from_rows(rows, where)
    raise QwmInputError("command file must be .json or .csv", path=where)


def command_schedule(command: str | None, commands_file: str | Path | None, seconds: float) -> list[Segment]:
    """The segments of a run of ``seconds``: ``--command`` (one segment) or ``--commands`` (a file), not both;
    neither: walk forward at 0.5 m/s."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise QwmInputError(f"--seconds must be positive (got {seconds:g})")
    if command is not None and commands_file is not None:
        raise QwmInputError("give --command or --commands, not both")
    if commands_file is not None:
        segments = load_commands(commands_file)
        late = [s for s in segments if s.start >= seconds]
        if late:
            raise QwmInputError(f"a segment starts at {late[0].start:g} s, not before the run ends (--seconds {seconds:g})",
                                path=str(commands_file))
        return segments
    return [Segment(0.0, *parse_command(command if command is not None else "0.5,0,0"))]


# ----------------------------------------------------------------------------- the exported policy


class ExportedPolicy:
    """An exported policy file (``qwm export``), stepped one observation at a time, recurrent state fed back.

    ``.pt``: TorchScript (``torch.jit.load``); ``.onnx``: ONNX Runtime (the ``deploy`` extra). The metadata is
    the file's ``qwm.json`` (:attr:`meta`).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        where = str(self.path)
        if not self.path.is_file():
            raise QwmInputError("policy file not found", path=where)
        self.format = POLICY_SUFFIXES.get(self.path.suffix.lower())
        if self.format is None:
            raise QwmInputError(f"not an exported policy (expected {' or '.join(POLICY_SUFFIXES)}, from qwm export)", path=where)
        self._run = self._load_onnx() if self.format == "onnx" else self._load_torchscript()
        for key in ("inputs", "outputs", "dims", "control"):
            if key not in self.meta:
                raise QwmInputError(f"qwm.json has no '{key}' (not a qwm export?)", path=where)
        dims = self.meta["dims"]
        if dims.get("obs") != 48 or dims.get("action") != T.NUM_JOINTS:
            raise QwmInputError(f"the policy's observation/action sizes are {dims.get('obs')}/{dims.get('action')}; "
                                f"play drives 48/{T.NUM_JOINTS}", path=where)
        self.recurrent = "feedback" in self.meta
        self.reset()

    @property
    def algo(self) -> str:
        return str(self.meta.get("algo", "?"))

    @property
    def robots(self) -> list[str]:
        """Robots the metadata has control facts for."""
        return [k for k, v in self.meta["control"].items() if isinstance(v, dict)]

    def _load_torchscript(self):
        import torch

        extra = {"qwm.json": ""}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch 2.13 deprecates torch.jit (export.py says why it stays)
                module = torch.jit.load(str(self.path), map_location="cpu", _extra_files=extra)
        except Exception as exc:
            raise QwmInputError(f"cannot load TorchScript ({_first_line(exc)})", path=str(self.path)) from None
        self.meta = self._parse_meta(extra["qwm.json"])
        names = self.meta["outputs"]

        def run(feed: dict) -> dict:
            args = [torch.from_numpy(feed[name]) for name in self.meta["inputs"]]
            with torch.no_grad():
                outs = module(*args)
            outs = outs if isinstance(outs, tuple) else (outs,)
            return {name: value.numpy() for name, value in zip(names, outs, strict=True)}

        return run

    def _load_onnx(self):
        try:
            import onnxruntime as ort
        except ImportError:
            raise QwmInputError("ONNX policies need onnxruntime: pip install 'qwm-newton[deploy]'") from None
        try:
            options = ort.SessionOptions()
            options.intra_op_num_threads = 1
            options.log_severity_level = 3
            session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise QwmInputError(f"cannot load ONNX ({_first_line(exc)})", path=str(self.path)) from None
        self.meta = self._parse_meta(session.get_modelmeta().custom_metadata_map.get("qwm.json", ""))
        names = [o.name for o in session.get_outputs()]

        def run(feed: dict) -> dict:
            return dict(zip(names, session.run(None, feed), strict=True))

        return run

    def _parse_meta(self, text: str) -> dict:
        if not text:
            raise QwmInputError("no qwm.json metadata (not written by qwm export)", path=str(self.path))
        try:
            meta = json.loads(text)
        except json.JSONDecodeError:
            raise QwmInputError("its qwm.json metadata is not valid JSON", path=str(self.path)) from None
        if not isinstance(meta, dict):
            raise QwmInputError("its qwm.json metadata is not an object", path=str(self.path))
        return meta

    def reset(self) -> None:
        """Start an episode: zero recurrent state, ``is_first`` on the next step."""
        self.first = True
        if self.recurrent:
            shapes = self.meta["state_shapes"]
            self.state = {name: np.zeros([1, *shape], np.float32) for name, shape in shapes.items()}
            self.state["prev_action"] = np.zeros((1, T.NUM_JOINTS), np.float32)

    def __call__(self, obs: np.ndarray, mu: np.ndarray, gait_shape: np.ndarray | None = None) -> np.ndarray:
        """The action [12] for one observation [48], mu [10] and, for a policy that takes it, the robot's gait
        shape [12] (:attr:`RobotControl.gait_shape`)."""
        feed = {"obs": np.asarray(obs, np.float32).reshape(1, -1), "mu": np.asarray(mu, np.float32).reshape(1, -1)}
        if "gait_shape" in self.meta["inputs"]:
            if gait_shape is None:
                raise ValueError("this policy's trot generator is shaped to each robot; pass the robot's gait shape")
            feed["gait_shape"] = np.asarray(gait_shape, np.float32).reshape(1, -1)
        if self.recurrent:
            feed.update(self.state, is_first=np.array([self.first]))
        outs = self._run(feed)
        if self.recurrent:
            self.state = {name: outs[source] for name, source in self.meta["feedback"].items()}
        self.first = False
        return np.asarray(outs["action"], dtype=np.float64).reshape(-1)


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


# ----------------------------------------------------------------------------- control facts


@dataclass
class RobotControl:
    """How one robot's actions become torques, and where it starts (from the policy's metadata)."""

    robot: str
    action_scale: float
    default_pos: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    effort_limit: np.ndarray
    saturation_effort: np.ndarray
    """[12] DC-motor peak torque (the effort limit where there is no curve)."""
    velocity_limit: np.ndarray
    """[12] DC-motor velocity limit (inf: no curve)."""
    base_height: float
    """Spawn height of the base (m)."""
    touchdown_height: float
    """Base height at which the feet touch flat ground in the default pose (m)."""
    mu: np.ndarray
    """[10] normalised morphology vector."""
    gait_shape: np.ndarray
    """[12] the robot's gait shape (:mod:`qwm_newton.robots.gait_shape`), the input of a policy whose trot generator
    is shaped to each robot."""
    source_joint_names: list[str] | None
    physics_dt: float
    decimation: int
    notes: list[str] = field(default_factory=list)

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.decimation

    @property
    def fall_height(self) -> float:
        return FALL_HEIGHT_FRACTION * self.touchdown_height


def robot_control(meta: dict, robot: str, where: str = "policy") -> RobotControl:
    """The :class:`RobotControl` of ``robot`` from an export's metadata; a robot the metadata lacks, or a joint
    count other than 12, is a one-line :class:`QwmInputError` (naming the robots it has)."""
    control = meta.get("control", {})
    robots = [k for k, v in control.items() if isinstance(v, dict)]
    if robot not in robots:
        raise QwmInputError(f"the policy has no control facts for robot '{robot}' (it has: {', '.join(robots) or 'none'})", path=where)
    entry = control[robot]

    def vector(key: str, default=None) -> np.ndarray:
        values = entry.get(key, default)
        if values is None:
            raise QwmInputError(f"qwm.json control[{robot}] has no '{key}'", path=where)
        out = np.array([np.inf if v is None else float(v) for v in values], dtype=float)
        if out.shape != (T.NUM_JOINTS,):
            raise QwmInputError(f"qwm.json control[{robot}].{key} has {out.size} joints; play drives {T.NUM_JOINTS}", path=where)
        return out

    effort = vector("effort_limit")
    notes: list[str] = []
    timing = meta.get("timing", DEFAULT_TIMING)
    facts = {k: entry.get(k) for k in ("base_height", "touchdown_height", "mu")}
    if any(v is None for v in facts.values()) or "velocity_limit" not in entry:
        facts, curve = _stage_facts(robot, meta, where)
        notes.append("spawn height, mu and DC-motor curve read from the shipped stage (the file predates them)")
    else:
        curve = (vector("saturation_effort"), vector("velocity_limit"))
    mu = np.asarray(facts["mu"], dtype=np.float32)
    default_pos = vector("default_joint_pos")
    # an export from before session 25 has no gait_shape: the same rule on its action scale, default pose and PD gains
    shape = vector("gait_shape") if "gait_shape" in entry else gait_shape(
        default_pos, float(entry["action_scale"]), vector("stiffness"), vector("damping")
    )
    return RobotControl(
        robot=robot, action_scale=float(entry["action_scale"]), default_pos=default_pos,
        stiffness=vector("stiffness"), damping=vector("damping"), effort_limit=effort,
        saturation_effort=curve[0], velocity_limit=curve[1],
        base_height=float(facts["base_height"]), touchdown_height=float(facts["touchdown_height"]), mu=mu,
        gait_shape=np.asarray(shape, dtype=np.float32),
        source_joint_names=entry.get("source_joint_names"), physics_dt=float(timing["physics_dt"]),
        decimation=int(timing["decimation"]), notes=notes,
    )


def _stage_facts(robot: str, meta: dict, where: str):
    """Spawn/touchdown height, mu and the DC-motor curve of a cohort robot from its shipped stage (the scene's
    rule: a curve where the stage gives both a peak torque and a velocity limit)."""
    from qwm_newton.morphology import MorphologyNormalizer, compute_mu_raw
    from qwm_newton.robots.cohort import ROBOT_IDS, stage_path
    from qwm_newton.robots.stage import open_stage, read_robot_stage
    from qwm_newton.sim.scene import load_robot

    if robot not in ROBOT_IDS:
        raise QwmInputError(f"qwm.json lacks the spawn height and mu of '{robot}'; re-export the policy", path=where)
    usd = open_stage(stage_path(robot))
    model = load_robot(stage_path(robot), usd)
    mu, _ = MorphologyNormalizer.from_dict(meta["mu_normalizer"]).transform(compute_mu_raw(read_robot_stage(stage_path(robot), usd)))
    curve = np.isfinite(model.saturation_effort) & np.isfinite(model.velocity_limit)
    sat = np.where(curve, model.saturation_effort, model.effort_limit)
    facts = {"base_height": model.base_height, "touchdown_height": model.touchdown_height, "mu": mu}
    return facts, (sat, np.where(curve, model.velocity_limit, np.inf))


def pd_torque(ctrl: RobotControl, target: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """The training scene's joint torque (``kernels.locomotion.pd_torques``): PD, then Isaac Lab's DC-motor
    clipping ``tau_max = clip(sat (1 - qd / v_max), 0, limit)``, ``tau_min = clip(sat (-1 - qd / v_max), -limit, 0)``
    (with no curve, ``v_max`` is infinite: plain clipping to the effort limit)."""
    command = ctrl.stiffness * (target - q) - ctrl.damping * qd
    ratio = qd / ctrl.velocity_limit
    tau_max = np.clip(ctrl.saturation_effort * (1.0 - ratio), 0.0, ctrl.effort_limit)
    tau_min = np.clip(ctrl.saturation_effort * (-1.0 - ratio), -ctrl.effort_limit, 0.0)
    return np.clip(command, tau_min, tau_max)


def build_observation(lin_vel_b, ang_vel_b, gravity_b, command, joint_pos_rel, joint_vel, prev_action) -> np.ndarray:
    """The env's noiseless 48-dim observation (``kernels.locomotion.compute_observations``), in
    :data:`~qwm_newton.sim.observation.OBS_GROUPS` order."""
    parts = (lin_vel_b, ang_vel_b, gravity_b, command, joint_pos_rel, joint_vel, prev_action)
    obs = np.concatenate([np.asarray(p, dtype=np.float32).reshape(-1) for p in parts])
    assert obs.shape == (sum(n for _, n in OBS_GROUPS),)
    return obs


# ----------------------------------------------------------------------------- the report


@dataclass
class SegmentReport:
    """One command segment of a run."""

    start: float
    """Start (s)."""
    end: float
    """End (s)."""
    command: list[float]
    """vx, vy (m/s), yaw rate (rad/s)."""
    steps: int
    """Control steps in the segment."""
    velocity_error: float
    """Mean |v_xy - cmd_xy| (m/s): base (COM) linear velocity in the base frame."""
    yaw_rate_error: float
    """Mean |yaw rate - cmd| (rad/s): base angular velocity about the base's z axis."""
    mean_velocity: list[float]
    """Mean measured vx, vy (m/s) and yaw rate (rad/s)."""
    falls: int
    """Falls within the segment (:data:`FALL_RULE`)."""
    mean_base_height: float
    """Mean height of the base frame above the ground (m)."""


@dataclass
class PlayReport:
    """One run of ``qwm play`` in one engine."""

    engine: str
    robot: str
    policy: str
    algo: str
    seconds: float
    control_dt: float
    physics_dt: float
    description: str | None
    segments: list[SegmentReport]
    falls: int
    fall_rule: str = FALL_RULE
    joint_map: dict[str, str] = field(default_factory=dict)
    """Template joint -> the description's joint (MuJoCo, or the video's model)."""
    video: str | None = None
    notes: list[str] = field(default_factory=list)


class _Recorder:
    """Per-segment sums over control steps."""

    def __init__(self, segments: list[Segment], seconds: float, control_dt: float):
        self.segments = segments
        self.seconds = seconds
        self.control_dt = control_dt
        n = len(segments)
        self.steps = np.zeros(n, int)
        self.vel_err = np.zeros(n)
        self.yaw_err = np.zeros(n)
        self.vel = np.zeros((n, 3))
        self.height = np.zeros(n)
        self.height_steps = np.zeros(n, int)
        self.falls = np.zeros(n, int)

    def index(self, t: float) -> int:
        k = 0
        for i, seg in enumerate(self.segments):
            if seg.start <= t + 1e-9:
                k = i
        return k

    def add(self, k: int, command, lin_vel_b, ang_vel_b, height: float | None, fell: bool) -> None:
        self.steps[k] += 1
        self.vel_err[k] += float(np.linalg.norm(np.asarray(lin_vel_b[:2]) - np.asarray(command[:2])))
        self.yaw_err[k] += abs(float(ang_vel_b[2]) - float(command[2]))
        self.vel[k] += [lin_vel_b[0], lin_vel_b[1], ang_vel_b[2]]
        if height is not None:
            self.height[k] += height
            self.height_steps[k] += 1
        self.falls[k] += int(fell)

    def reports(self) -> list[SegmentReport]:
        out = []
        for k, seg in enumerate(self.segments):
            end = self.segments[k + 1].start if k + 1 < len(self.segments) else self.seconds
            n = max(int(self.steps[k]), 1)
            out.append(SegmentReport(
                start=seg.start, end=min(end, self.seconds), command=list(seg.command), steps=int(self.steps[k]),
                velocity_error=float(self.vel_err[k] / n), yaw_rate_error=float(self.yaw_err[k] / n),
                mean_velocity=[float(v) for v in self.vel[k] / n], falls=int(self.falls[k]),
                mean_base_height=float(self.height[k] / max(int(self.height_steps[k]), 1)),
            ))
        return out


def reports_to_json(reports: list[PlayReport]) -> str:
    """JSON text of a play: ``{"runs": [report, ...]}`` (one per engine)."""
    return json.dumps({"runs": [asdict(r) for r in reports]}, indent=2)


# ----------------------------------------------------------------------------- video


@dataclass(frozen=True)
class VideoSpec:
    """Where and how to write a run's video."""

    path: Path
    fps: int = 30
    width: int = 640
    height: int = 480

    def frames(self, seconds: float) -> int:
        """Frames of a run of ``seconds`` (one per 1/fps s, from t = 0)."""
        return int(round(seconds * self.fps))

    def for_engine(self, engine: str, several: bool) -> VideoSpec:
        """The file of ``engine``'s video: the path itself, or ``<stem>_<engine><suffix>`` when several engines run."""
        if not several:
            return self
        return VideoSpec(self.path.with_name(f"{self.path.stem}_{engine}{self.path.suffix}"), self.fps, self.width, self.height)


def check_video(path: str | Path | None, fps: int, width: int, height: int) -> VideoSpec | None:
    """A :class:`VideoSpec` for ``--video`` (None: no video); a suffix other than .mp4/.gif, a directory or a bad
    size/rate is a one-line :class:`QwmInputError`."""
    if path is None:
        return None
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise QwmInputError(f"--video must end in {' or '.join(VIDEO_SUFFIXES)} (got '{path.suffix or path.name}')", path=str(path))
    if path.is_dir():
        raise QwmInputError("--video is a directory; give a file name such as gait.mp4", path=str(path))
    if not 1 <= fps <= 120:
        raise QwmInputError(f"--fps must be between 1 and 120 (got {fps})")
    if not (16 <= width <= 4096 and 16 <= height <= 4096) or width % 2 or height % 2:
        raise QwmInputError(f"--width/--height must be even numbers of pixels from 16 to 4096 (got {width}x{height})")
    return VideoSpec(path, fps, width, height)


class _VideoWriter:
    """Frames -> an .mp4 (imageio + imageio-ffmpeg, H.264) or .gif (Pillow), written to a temporary file beside
    the target and renamed over it when complete (an aborted run leaves no file)."""

    def __init__(self, spec: VideoSpec):
        self.spec = spec
        self.tmp = spec.path.with_name(f".{spec.path.stem}.tmp{spec.path.suffix}")
        try:
            spec.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp.touch()
        except OSError as exc:
            raise QwmInputError(f"cannot write the video ({exc.strerror or exc})", path=str(spec.path)) from None
        self.frames = 0
        self._gif: list = []
        self._mp4 = None
        if spec.path.suffix.lower() == ".mp4":
            try:
                import imageio.v2 as imageio
                import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio writes with)
            except ImportError:
                self.abort()
                raise QwmInputError("an .mp4 video needs imageio and imageio-ffmpeg (pip install -e '.[dev]'); or write a .gif") from None
            self._mp4 = imageio.get_writer(
                str(self.tmp), format="FFMPEG", mode="I", fps=spec.fps, codec="libx264", macro_block_size=1,
                pixelformat="yuv420p", quality=7, ffmpeg_log_level="error",
            )

    def add(self, frame: np.ndarray) -> None:
        if self._mp4 is not None:
            self._mp4.append_data(frame)
        else:
            from PIL import Image

            self._gif.append(Image.fromarray(frame).quantize(colors=255, method=Image.Quantize.MEDIANCUT))
        self.frames += 1

    def close(self) -> None:
        if self._mp4 is not None:
            self._mp4.close()
        elif self._gif:
            duration = int(round(1000.0 / self.spec.fps))
            self._gif[0].save(self.tmp, format="GIF", save_all=True, append_images=self._gif[1:], duration=duration, loop=0)
        self.tmp.replace(self.spec.path)

    def abort(self) -> None:
        if self._mp4 is not None:
            try:
                self._mp4.close()
            except Exception:  # noqa: BLE001  (the file is deleted anyway)
                pass
        self.tmp.unlink(missing_ok=True)


def _overlay(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    """``lines`` written on the top-left corner of ``frame`` over a dark box (Pillow)."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    size = max(10, frame.shape[0] // 30)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    boxes = [draw.textbbox((0, 0), line, font=font) for line in lines]
    width = max(b[2] for b in boxes) + 12
    step = max(b[3] - b[1] for b in boxes) + 4
    draw.rectangle([0, 0, width, 8 + step * len(lines)], fill=(0, 0, 0))
    for k, line in enumerate(lines):
        draw.text((6, 4 + k * step), line, fill=(255, 255, 255), font=font)
    return np.asarray(image)


class _Filmer:
    """Renders the frames of a run at 1/fps s, from a :class:`~qwm_newton.eval.mujoco_robot.MujocoRobot`'s state."""

    def __init__(self, spec: VideoSpec, robot, ctrl: RobotControl, engine: str, seconds: float):
        from qwm_newton.eval.mujoco_robot import FrameRenderer

        self.spec = spec
        self.engine = engine
        self.total = spec.frames(seconds)
        self.writer = _VideoWriter(spec)
        try:
            self.renderer = FrameRenderer(robot, spec.width, spec.height, distance=max(1.2, 5.0 * ctrl.touchdown_height))
        except BaseException:
            self.writer.abort()
            raise

    def due(self, t: float) -> int:
        """Frames due at time ``t`` (the frames up to t not yet written)."""
        wanted = min(self.total, int(math.floor(t * self.spec.fps + 1e-6)) + 1)
        return max(0, wanted - self.writer.frames)

    def film(self, t: float, command, lin_vel_b, ang_vel_b, falls: int) -> None:
        n = self.due(t)
        if n == 0:
            return
        lines = [
            f"{self.engine}  t {t:5.2f} s  falls {falls}",
            f"cmd   vx {command[0]:+.2f}  vy {command[1]:+.2f}  yaw {command[2]:+.2f}",
            f"meas  vx {lin_vel_b[0]:+.2f}  vy {lin_vel_b[1]:+.2f}  yaw {ang_vel_b[2]:+.2f}",
        ]
        frame = _overlay(self.renderer.render(), lines)
        for _ in range(n):
            self.writer.add(frame)

    def close(self) -> None:
        self.renderer.close()
        self.writer.close()

    def abort(self) -> None:
        self.renderer.close()
        self.writer.abort()


# ----------------------------------------------------------------------------- engines


def _tilted(gravity_b) -> bool:
    return float(gravity_b[2]) > -math.cos(MAX_TILT)


def _run_mujoco(policy: ExportedPolicy, ctrl: RobotControl, robot, segments, seconds: float, filmer, progress) -> tuple[_Recorder, int]:
    """The closed loop in MuJoCo (module docstring). Returns the recorder and the falls."""
    steps = int(round(seconds / ctrl.control_dt))
    rec = _Recorder(segments, seconds, ctrl.control_dt)
    robot.reset(ctrl.base_height, ctrl.default_pos)
    policy.reset()
    prev_action = np.zeros(T.NUM_JOINTS)
    falls = 0
    state = robot.proprioception()
    for i in range(steps):
        t = i * ctrl.control_dt
        k = rec.index(t)
        command = segments[k].command
        if filmer is not None:
            filmer.film(t, command, state["lin_vel_b"], state["ang_vel_b"], falls)
        obs = build_observation(
            state["lin_vel_b"], state["ang_vel_b"], state["gravity_b"], command,
            state["joint_pos"] - ctrl.default_pos, state["joint_vel"], prev_action,
        )
        action = np.nan_to_num(policy(obs, ctrl.mu, ctrl.gait_shape), nan=0.0, posinf=0.0, neginf=0.0)
        target = ctrl.default_pos + ctrl.action_scale * action
        for _ in range(ctrl.decimation):
            q = robot.data.qpos[robot.qpos_adr]
            qd = robot.data.qvel[robot.dof_adr]
            robot.physics_step(pd_torque(ctrl, target, q, qd))
        prev_action = action
        state = robot.proprioception()
        finite = all(np.all(np.isfinite(v)) for v in state.values())
        height = float(state["base_pos"][2]) if finite else None
        fell = (not finite) or _tilted(state["gravity_b"]) or height < ctrl.fall_height or robot.trunk_touches_floor()
        if finite:
            rec.add(k, command, state["lin_vel_b"], state["ang_vel_b"], height, fell)
        else:
            rec.falls[k] += 1
        if fell:
            falls += 1
            robot.reset(ctrl.base_height, ctrl.default_pos)
            policy.reset()
            prev_action = np.zeros(T.NUM_JOINTS)
            state = robot.proprioception()
        if progress is not None:
            progress()
    if filmer is not None:
        filmer.film(steps * ctrl.control_dt, segments[-1].command, state["lin_vel_b"], state["ang_vel_b"], falls)
    return rec, falls


def _newton_env(robot: str, ctrl: RobotControl, meta: dict, seconds: float):
    from qwm_newton.morphology import MorphologyNormalizer
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    long = max(seconds + 10.0, 20.0)  # no time-out and no command resampling within the run
    cfg = EnvConfig(
        robots=(robot,), num_envs=1, observation_noise=False, randomize=False,
        episode_length_s=long, command_resampling_s=(long, long),
    )
    return HeteroLocomotionEnv(cfg, mu_normalizer=MorphologyNormalizer.from_dict(meta["mu_normalizer"]))


def _compare_newton_control(env, ctrl: RobotControl) -> list[str]:
    """Where the env's own PD (from the stage) differs from the exported control facts."""
    scene = env.scene
    diffs = []
    pairs = (
        ("action scale", np.array([scene.action_scale_np[0]]), np.array([ctrl.action_scale])),
        ("stiffness", scene.stiffness_np[0], ctrl.stiffness),
        ("damping", scene.damping_np[0], ctrl.damping),
        ("default pose", scene.default_pos.numpy()[0], ctrl.default_pos),
        ("effort limit", scene.effort_limit.numpy()[0], ctrl.effort_limit),
    )
    for name, env_value, exported in pairs:
        if not np.allclose(env_value, exported, rtol=1e-4, atol=1e-5):
            diffs.append(name)
    if not np.allclose(env.mu.cpu().numpy()[0], ctrl.mu, atol=1e-4):
        diffs.append("mu")
    if diffs:
        verb = "differs" if len(diffs) == 1 else "differ"
        return [f"the exported {', '.join(diffs)} {verb} from the Newton scene's (the scene simulates its stage's)"]
    return []


def _run_newton(policy: ExportedPolicy, ctrl: RobotControl, env, segments, seconds: float, filmer, video_robot, progress):
    """The same schedule in the project's env, the exported policy in the loop. Returns the recorder and the falls."""
    import torch

    steps = int(round(seconds / env.control_dt))
    rec = _Recorder(segments, seconds, env.control_dt)
    env.reset()
    policy.reset()
    falls = 0

    def observe(command) -> np.ndarray:
        env.set_commands([command])  # the schedule's command, not the env's sampler
        return env.obs_clean_t[0].cpu().numpy().copy()  # noise is off: policy obs == clean obs

    def film(t: float, command, falls: int) -> None:
        if filmer is None or filmer.due(t) == 0:
            return
        s = env.privileged_state()
        q = s["base_quat"][0].cpu().numpy()  # x y z w
        video_robot.set_state(s["base_pos"][0].cpu().numpy(), [q[3], q[0], q[1], q[2]], s["joint_pos"][0].cpu().numpy())
        filmer.film(t, command, s["base_lin_vel_b"][0].cpu().numpy(), s["base_ang_vel_b"][0].cpu().numpy(), falls)

    for i in range(steps):
        t = i * env.control_dt
        k = rec.index(t)
        command = segments[k].command
        film(t, command, falls)
        obs = observe(command)
        if bool(env.is_first[0]):
            policy.reset()
        action = policy(obs, ctrl.mu, ctrl.gait_shape)
        _, _, _, extras = env.step(torch.as_tensor(action, dtype=torch.float32)[None])
        if bool(extras["terminated"][0]):
            # the env has reset the robot: the step's end state is the final observation (no height kept)
            final = extras["final_observation"][0].cpu().numpy()
            rec.add(k, command, final[0:3], final[3:6], None, True)
            falls += 1
        else:
            s = env.privileged_state()
            lin, ang = s["base_lin_vel_b"][0].cpu().numpy(), s["base_ang_vel_b"][0].cpu().numpy()
            gravity = s["obs"][0, slice(*obs_channels("gravity"))].cpu().numpy()  # the clean observation's
            height = float(s["base_pos"][0, 2])
            fell = height < ctrl.fall_height or _tilted(gravity)
            rec.add(k, command, lin, ang, height, fell)
            if fell:
                falls += 1
                env.reset()
        if progress is not None:
            progress()
    film(steps * env.control_dt, segments[-1].command, falls)
    return rec, falls


# ----------------------------------------------------------------------------- play


def parse_engines(text: str) -> list[str]:
    """``"mujoco"``, ``"newton"``, ``"mujoco,newton"`` or ``"both"`` -> the engines to run, in that order."""
    names = [n.strip().lower() for n in str(text).split(",") if n.strip()]
    if names == ["both"]:
        names = list(ENGINES)
    bad = [n for n in names if n not in ENGINES]
    if bad or not names:
        raise QwmInputError(f"unknown engine '{bad[0] if bad else text}' (choose {', '.join(ENGINES)}, or both)")
    return list(dict.fromkeys(names))


def play(
    policy_path: str | Path,
    robot: str,
    *,
    engines: list[str],
    segments: list[Segment],
    seconds: float,
    description: str | Path | None = None,
    video: VideoSpec | None = None,
    passive: str = "keep",
    progress: bool = False,
) -> list[PlayReport]:
    """Run the exported policy at ``policy_path`` on ``robot`` in each of ``engines`` (module docstring) for
    ``seconds`` on the command ``segments``; optionally write a video per engine. One report per engine.

    Every input is checked before a step runs: the file and its metadata against the robot (robot present,
    12 joints), the description (MuJoCo compiles it, 12 hinge joints that map to the legs), the engines, and
    that a video has a description to render with.
    """
    from qwm_newton.eval.mujoco_robot import load_description, prefer_headless_gl

    prefer_headless_gl()  # before anything imports mujoco (Newton's solver does)
    for engine in engines:
        if engine not in ENGINES:
            raise QwmInputError(f"unknown engine '{engine}' (choose {', '.join(ENGINES)})")
    policy = ExportedPolicy(policy_path)
    ctrl = robot_control(policy.meta, robot, str(policy_path))
    if "mujoco" in engines and description is None:
        raise QwmInputError("--engine mujoco needs --description PATH (the robot's MJCF or URDF)")
    if video is not None and description is None:
        raise QwmInputError("--video needs --description PATH: the video is rendered with MuJoCo from the robot's description")

    def mujoco_robot():
        return load_description(
            description, physics_dt=ctrl.physics_dt, damping=ctrl.damping, source_joint_names=ctrl.source_joint_names,
            passive=passive, image_size=(video.width, video.height) if video else (640, 480),
        )

    checked = mujoco_robot() if description is not None else None  # a bad description fails before any run
    reports = []
    several = len(engines) > 1
    from rich.progress import Progress

    for engine in engines:
        notes = list(ctrl.notes)
        sim = checked if (engine == "mujoco" and checked is not None) else (mujoco_robot() if description is not None else None)
        checked = None
        spec = video.for_engine(engine, several) if video is not None else None
        env = _newton_env(robot, ctrl, policy.meta, seconds) if engine == "newton" else None
        if env is not None:
            notes += _compare_newton_control(env, ctrl)
        filmer = _Filmer(spec, sim, ctrl, engine, seconds) if spec is not None else None
        try:
            with Progress(transient=True, disable=not progress) as bar:
                task = bar.add_task(f"{engine}: {robot}", total=int(round(seconds / ctrl.control_dt)))

                def advance() -> None:
                    bar.advance(task)

                if engine == "mujoco":
                    rec, falls = _run_mujoco(policy, ctrl, sim, segments, seconds, filmer, advance)
                else:
                    rec, falls = _run_newton(policy, ctrl, env, segments, seconds, filmer, sim, advance)
        except BaseException:
            if filmer is not None:
                filmer.abort()
            raise
        if filmer is not None:
            filmer.close()
        if engine == "mujoco":
            notes += sim.notes
        reports.append(PlayReport(
            engine=engine, robot=robot, policy=str(policy_path), algo=policy.algo, seconds=float(seconds),
            control_dt=ctrl.control_dt, physics_dt=ctrl.physics_dt,
            description=str(description) if description is not None else None, segments=rec.reports(), falls=falls,
            joint_map=dict(zip(T.JOINT_NAMES, sim.joint_names, strict=True)) if sim is not None else {},
            video=str(spec.path) if spec is not None else None, notes=notes,
        ))
    return reports
