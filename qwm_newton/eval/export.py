"""Frozen-policy export: TorchScript (``.pt``) or ONNX (``.onnx``), the same for every algorithm's checkpoint.

:func:`export_policy` writes the deterministic policy of a checkpoint (QWM: encoder, RSSM posterior and the
actor's mean, one control step with the recurrent state as explicit inputs and outputs; PPO variants: the
rsl_rl actor's mean, an MLP or bot-ppo's Body Transformer) as a file that needs neither this package nor the
simulator, with the metadata a deployment needs (:func:`policy_metadata`): in TorchScript as the ``qwm.json``
extra file, in ONNX as the model's ``qwm.json`` metadata prop, the same JSON text in both.

TorchScript stays beside ONNX although torch deprecates ``torch.jit``: rsl_rl's users and tools load
policies with ``torch.jit.load``. ``onnx`` and ``onnxscript`` (the ``deploy`` extra) are imported only when an
ONNX file is written.
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint

FORMATS: dict[str, str] = {"torchscript": ".pt", "onnx": ".onnx"}
"""Export formats and the file suffix that selects each."""

ONNX_OPSET = 18
"""The ONNX opset written: what rsl_rl's own ONNX export writes, loaded by ONNX Runtime 1.14 and later."""

QWM_INPUTS = ["obs", "mu", "deter", "stoch", "prev_action", "is_first"]
QWM_OUTPUTS = ["action", "deter_out", "stoch_out"]
QWM_FEEDBACK = {"deter": "deter_out", "stoch": "stoch_out", "prev_action": "action"}
"""For each recurrent input, the output of the previous step it takes (zeros, with ``is_first`` true, at the start)."""
GAIT_INPUT, GAIT_OUTPUT = "gait_phase", "gait_phase_out"
"""The extra recurrent input and output of a QWM policy with a gait generator: the phase [N] its last action was taken
at (inserted before ``is_first``; the step restarts it at 0 where ``is_first``)."""
SHAPE_INPUT = "gait_shape"
"""The input of a QWM policy whose gait generator is shaped to each robot: the robot's gait shape [N, 12] (``qwm.json``'s
``control.<robot>.gait_shape``, constant like ``mu``; inserted after ``gait_phase``)."""


def export_format(out: str | Path, fmt: str | None = None) -> str:
    """``"torchscript"`` or ``"onnx"``: ``fmt`` when given, else from the suffix of ``out`` (``.pt``, ``.onnx``);
    a one-line :class:`QwmInputError` for an unknown format or a suffix that is neither."""
    if fmt is not None:
        name = fmt.strip().lower()
        if name not in FORMATS:
            raise QwmInputError(f"unknown export format '{fmt}' (choose {' or '.join(FORMATS)})")
        return name
    suffix = Path(out).suffix.lower()
    for name, known in FORMATS.items():
        if suffix == known:
            return name
    choices = ", ".join(f"{s} for {n}" for n, s in FORMATS.items())
    what = f"the suffix '{suffix}'" if suffix else "a file name without a suffix"
    raise QwmInputError(f"cannot tell the export format from {what} ({choices}); rename the file or pass --format", path=str(out))


def export_policy(checkpoint: str | Path, out: str | Path, fmt: str | None = None) -> Path:
    """Write the checkpoint's deterministic policy to ``out`` as TorchScript or ONNX (``fmt``, else from the
    suffix: :func:`export_format`); metadata (:func:`policy_metadata`) embedded. Returns ``out``.

    QWM: ``(obs[N,48], mu[N,10], deter, stoch, prev_action[N,12], is_first[N] bool) -> (action, deter_out,
    stoch_out)``; start with zero ``deter``/``stoch``/``prev_action`` and ``is_first`` true, then feed back
    ``deter_out``, ``stoch_out`` and ``action``; a policy with a gait generator also takes ``gait_phase[N]`` (before
    ``is_first``) and returns ``gait_phase_out``, fed back likewise (``qwm.json``'s ``feedback``), and, when the
    generator is shaped to each robot, ``gait_shape[N,12]`` after it (the robot's ``control.<robot>.gait_shape``).
    PPO variants: ``(obs[N,48], mu[N,10]) -> action`` (mu ignored unless the actor reads it: pme-ppo, and bot-ppo
    with ``BoTConfig.use_mu``). TorchScript takes any batch N; ONNX has batch 1 (static shapes, the onboard case).
    """
    from qwm_newton.atomic_file import atomic_output, check_output

    out = check_output(out, "policy", "e.g. policy.pt or policy.onnx")
    fmt = export_format(out, fmt)
    ckpt = load_checkpoint(checkpoint)
    # the temporary file exists before the tracing: an output that cannot be written is found at once
    with atomic_output(out, "policy", out.with_name(f".{out.name}.tmp")) as tmp, open(tmp, "wb") as fh:
        module, meta = policy_module(ckpt)
        if fmt == "onnx":
            _write_onnx(module, meta, fh)
        else:
            _write_torchscript(module, meta, fh)
    return out


# ----------------------------------------------------------------------------- the policy as tensors


class _QWMStep(torch.nn.Module):
    """One deterministic QWM control step as a pure function of tensors (for tracing)."""

    def __init__(self, agent):
        super().__init__()
        self.world_model = agent.world_model
        self.actor_critic = agent.actor_critic

    def step(self, obs, mu, deter, stoch, prev_action, is_first, phase, shape=None):
        """The joint targets and the posterior of :meth:`QWMAgent.act` (deterministic), ``phase``: the gait phase of
        this step (None without a generator), ``shape``: the robots' gait shapes (a shaped generator only)."""
        wm, ac = self.world_model, self.actor_critic
        embed = wm.encoder(obs, mu if wm.encoder.use_mu else None)
        state = {"deter": deter, "stoch": stoch}
        # the posterior of QWMAgent.act's obs_step (its prior is not used by the policy)
        post = wm.rssm.post_step(
            state, prev_action, embed, mu if wm.rssm.use_mu else None, is_first, sample=False, command=wm.command(obs)
        )
        action = ac.policy(ac.policy_inputs(wm.rssm.feature(post), phase)).mean
        return ac.joint_targets(action, phase, wm.command(obs), shape), post

    def forward(self, obs, mu, deter, stoch, prev_action, is_first):
        action, post = self.step(obs, mu, deter, stoch, prev_action, is_first, None)
        return action, post["deter"], post["stoch"]


class _QWMGaitStep(_QWMStep):
    """:class:`_QWMStep` of a policy with a gait generator: the phase is one more recurrent input and output."""

    def forward(self, obs, mu, deter, stoch, prev_action, gait_phase, is_first):
        phase = self.actor_critic.gait.step_phase(gait_phase, is_first)
        action, post = self.step(obs, mu, deter, stoch, prev_action, is_first, phase)
        return action, post["deter"], post["stoch"], phase


class _QWMShapedGaitStep(_QWMStep):
    """:class:`_QWMGaitStep` of a generator shaped to each robot: the robots' gait shapes are one more input."""

    def forward(self, obs, mu, deter, stoch, prev_action, gait_phase, gait_shape, is_first):
        phase = self.actor_critic.gait.step_phase(gait_phase, is_first)
        action, post = self.step(obs, mu, deter, stoch, prev_action, is_first, phase, gait_shape)
        return action, post["deter"], post["stoch"], phase


class _PPOStep(torch.nn.Module):
    """The rsl_rl actor's mean on [obs, (mu)] (for tracing)."""

    def __init__(self, jit_actor, uses_mu: bool):
        super().__init__()
        self.actor = jit_actor
        self.uses_mu = uses_mu

    def forward(self, obs, mu):
        x = torch.cat([obs, mu], dim=-1) if self.uses_mu else obs
        return self.actor(x)


TORQUE_LIMIT_RULE = (
    "clip(torque, tau_min, tau_max) with tau_max = clip(saturation_effort * (1 - qd / velocity_limit), 0, effort_limit), "
    "tau_min = clip(saturation_effort * (-1 - qd / velocity_limit), -effort_limit, 0); velocity_limit null: +-effort_limit"
)
"""The torque limit of the scene's PD (``kernels.locomotion.dc_motor_torque``), as the metadata states it."""


def _deployment_facts(model, usd, normalizer) -> dict:
    """What a deployment needs of one robot beyond its gains (``qwm play`` reads it): the template's and the
    description's joint names in the policy's joint order, the spawn and touchdown base heights, the DC-motor
    torque-speed curve per joint (velocity limit null: plain clipping to the effort limit, as the scene does
    where a stage gives no curve), and the robot's mu normalised by the training cohort's normaliser."""
    import numpy as np

    from qwm_newton.morphology import compute_mu_raw
    from qwm_newton.robots import template as T
    from qwm_newton.robots.stage import read_robot_stage

    root = usd.GetDefaultPrim().GetPath().AppendChild(T.JOINTS_SCOPE)
    sources = []
    for name in T.JOINT_NAMES:
        attr = usd.GetPrimAtPath(root.AppendChild(name)).GetAttribute("qwm:sourceName")
        sources.append(str(attr.Get()) if attr.IsValid() and attr.Get() else None)
    curve = np.isfinite(model.saturation_effort) & np.isfinite(model.velocity_limit)
    mu, _ = normalizer.transform(compute_mu_raw(read_robot_stage(model.stage, usd)))
    return {
        "joint_names": list(T.JOINT_NAMES),
        "source_joint_names": sources,
        "base_height": float(model.base_height),
        "touchdown_height": float(model.touchdown_height),
        "saturation_effort": [float(s if c else e) for s, e, c in zip(model.saturation_effort, model.effort_limit, curve, strict=True)],
        "velocity_limit": [float(v) if c else None for v, c in zip(model.velocity_limit, curve, strict=True)],
        "mu": [float(v) for v in mu],
    }


def _control_metadata(robots, mu_normalizer: dict) -> dict:
    """Per robot, how an action becomes a joint target and a torque in training (deployment needs it)."""
    from qwm_newton.morphology import MorphologyNormalizer
    from qwm_newton.robots.stage import open_stage
    from qwm_newton.sim.env import resolve_stage
    from qwm_newton.sim.scene import control_gains, load_robot

    control = {
        "joint_target": "default_joint_pos + action_scale * action",
        "torque": "stiffness * (target - q) - damping * qd",
        "torque_limit": TORQUE_LIMIT_RULE,
    }
    normalizer = MorphologyNormalizer.from_dict(mu_normalizer)
    for robot in dict.fromkeys(robots):
        stage = resolve_stage(robot)
        usd = open_stage(stage)
        model = load_robot(stage, usd)
        control[robot] = control_gains(model).as_json() | _deployment_facts(model, usd, normalizer)
    return control


def policy_metadata(ckpt: Checkpoint) -> dict:
    """The ``qwm.json`` of an export without its I/O (:func:`policy_module` adds that): algo, cohort, holdout,
    the training cohort's mu normaliser, the control timing, and per robot the action scale, default pose,
    PD gains, torque limits (with the DC-motor curve), base heights, joint names and normalised mu the policy
    was trained with."""
    from qwm_newton.sim.scene import SceneConfig

    meta = {"algo": ckpt.algo, "cohort": ckpt.cohort, "holdout": ckpt.holdout, "mu_normalizer": ckpt.mu_normalizer}
    scene = SceneConfig()  # training always runs the scene's default timing
    meta["timing"] = {"physics_dt": scene.physics_dt, "decimation": scene.decimation, "control_dt": scene.control_dt}
    meta["control"] = _control_metadata([*ckpt.cohort, *ckpt.holdout], ckpt.mu_normalizer)
    return meta


def policy_module(ckpt: Checkpoint) -> tuple[torch.nn.Module, dict]:
    """``(module, meta)``: the deterministic policy step of any algorithm's checkpoint in eval mode on the CPU, and
    its full ``qwm.json`` (:func:`policy_metadata` with ``inputs``, ``outputs`` and, for QWM, ``state_shapes`` and
    ``feedback``: the output each recurrent input takes at the next step)."""
    meta = policy_metadata(ckpt)
    if ckpt.algo == "qwm":
        from qwm_newton.eval.evaluate import _qwm_agent

        agent = _qwm_agent(ckpt, "cpu")
        cfg = agent.config
        gait = cfg.gait.enabled
        shaped = gait and cfg.gait.robot_shape
        module = (_QWMShapedGaitStep if shaped else _QWMGaitStep if gait else _QWMStep)(agent).eval()
        meta["inputs"], meta["outputs"] = list(QWM_INPUTS), list(QWM_OUTPUTS)
        meta["state_shapes"] = {"deter": [cfg.rssm.deter], "stoch": [cfg.rssm.stoch, cfg.rssm.classes]}
        meta["feedback"] = dict(QWM_FEEDBACK)
        meta["dims"] = {"obs": cfg.obs_dim, "mu": cfg.mu_dim, "action": cfg.action_dim}
        if gait:
            meta["inputs"].insert(meta["inputs"].index("is_first"), GAIT_INPUT)
            meta["outputs"].append(GAIT_OUTPUT)
            meta["state_shapes"][GAIT_INPUT] = []
            meta["feedback"][GAIT_INPUT] = GAIT_OUTPUT
        if shaped:
            meta["inputs"].insert(meta["inputs"].index("is_first"), SHAPE_INPUT)
            meta["dims"][SHAPE_INPUT] = cfg.action_dim
    else:
        from qwm_newton.learning.ppo import load_ppo_policy

        policy, _ = load_ppo_policy(ckpt)
        uses_mu = "morphology" in policy.obs_groups
        module = _PPOStep(policy.actor.as_jit(), uses_mu).eval()
        meta["inputs"], meta["outputs"] = ["obs", "mu"], ["action"]
        meta["dims"] = {"obs": 48, "mu": 10, "action": 12}
    return module, meta


def example_inputs(meta: dict, batch: int) -> tuple[torch.Tensor, ...]:
    """Zero inputs of the policy step described by ``meta`` (the first env starts an episode)."""
    dims = meta["dims"]
    inputs = [torch.zeros(batch, dims["obs"]), torch.zeros(batch, dims["mu"])]
    if "state_shapes" in meta:
        shapes = meta["state_shapes"]
        inputs += [torch.zeros(batch, *shapes["deter"]), torch.zeros(batch, *shapes["stoch"]), torch.zeros(batch, dims["action"])]
        if GAIT_INPUT in shapes:
            inputs.append(torch.zeros(batch))
        if SHAPE_INPUT in meta["inputs"]:
            inputs.append(torch.ones(batch, dims[SHAPE_INPUT]))
        inputs.append(torch.arange(batch) == 0)
    return tuple(inputs)


# ----------------------------------------------------------------------------- writers


def _write_torchscript(module: torch.nn.Module, meta: dict, fh) -> None:
    # traced at batch 2 so that nothing in the graph is specialised to a single env
    with torch.no_grad():
        traced = torch.jit.trace(module, example_inputs(meta, 2), check_trace=False)
    torch.jit.save(traced, fh, _extra_files={"qwm.json": json.dumps(meta)})


@contextlib.contextmanager
def _quiet_onnx_exporter() -> Iterator[None]:
    """Silence what torch's ONNX exporter says on every export that the user cannot act on (the torchvision ops
    it skips when torchvision is absent; a deprecation inside torch.export's pytree code)."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


def _write_onnx(module: torch.nn.Module, meta: dict, fh) -> None:
    """ONNX at batch 1 with the metadata as the ``qwm.json`` metadata prop.

    The exporter is torch.export-based (``dynamo=True``, torch's default since 2.9): the TorchScript-based one
    (``dynamo=False``) is deprecated with ``torch.jit`` and warns on every call. Both give the same graph for
    these policies (plain MLPs, a GRU cell, argmax latents; no data-dependent control flow) and both run on
    the CPU; the export's shapes are static (batch 1), and the weights are stored inside the file
    (``external_data=False``) so that the export is one file.
    """
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch.onnx's exporter needs it; fail here with the install hint)
    except ImportError as exc:
        raise QwmInputError(f"ONNX export needs the deploy extra: pip install 'qwm-newton[deploy]' ({exc})") from None
    with torch.no_grad(), _quiet_onnx_exporter():
        program = torch.onnx.export(
            module,
            example_inputs(meta, 1),
            None,
            dynamo=True,
            verbose=False,
            input_names=meta["inputs"],
            output_names=meta["outputs"],
            opset_version=ONNX_OPSET,
            external_data=False,
        )
    proto = program.model_proto
    onnx.helper.set_model_props(proto, {"qwm.json": json.dumps(meta)})
    onnx.checker.check_model(proto)
    fh.write(proto.SerializeToString())
