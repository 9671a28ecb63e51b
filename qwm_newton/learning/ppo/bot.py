"""Body Transformer actor and critic of ``bot-ppo``: :class:`BoTModel`, an rsl_rl model class like ``MLPModel``.

After Sferrazza, Huang, Liu, Lee and Abbeel, "Body Transformer: Leveraging Robot Embodiment for Policy
Learning", 2024 (arXiv 2408.06316), in its **BoT-Mix** variant by default: transformer layers whose attention
is masked by the robot's kinematic graph alternate with unmasked (full-attention) layers, the first one
masked, as the paper's code does (``MixedTransformerEncoder`` with ``first_hard_layer=0``). The BoT-Hard
variant (every layer masked) is ``BoTConfig(layout="hard")``.

The robot is the template's (:mod:`qwm_newton.robots.template`), the same for every robot of the cohort, so one
model serves them all. Its 13 nodes (:func:`node_features`) each get a token:

* node 0, the base: base linear and angular velocity, projected gravity and the command (12 channels of the
  observation), plus whatever follows the 48 proprioceptive channels in the model's input (mu, 10, when the
  ``morphology`` group is read: ``BoTConfig.use_mu``);
* node 1 + j, joint j of :data:`qwm_newton.robots.template.JOINT_NAMES`: its position, velocity and last action.

Each node has its own linear embedding (the paper's node-specific tokenizers), a learned per-node embedding
is added (the paper's ``embed_absolute_position``), and the layers are PyTorch's post-norm encoder layer
(attention, add and LayerNorm, ReLU feed-forward, add and LayerNorm; no dropout), written out with an
additive attention mask so that TorchScript and ONNX export them as they run. The mask
(:func:`attention_mask`) lets a node attend to itself, its parent and its children: base -> hip abduction
-> hip flexion -> knee per leg. After ``L`` masked layers (and no full one) a token depends only on the
nodes within ``L`` edges of it.

Readouts: ``joints`` (the actor) decodes one action per joint token with a linear head shared by the 12
joint tokens (the paper's code uses one head per node; here the node identity is already in the token);
``pool`` (the critic) maps the mean of the 13 tokens to the value (the paper averages per-node values).
Transformer weights are initialised as the paper's code does (normal, std 0.02, and zero biases; the
attention's input projection Xavier-uniform); the tokenizers and heads keep PyTorch's default initialisation.
The paper's A1 policy also squashes the action mean by tanh (``mu_activation``); here the mean stays
unbounded, as the MLP actor's, so that the baselines differ in the network only.

:class:`BoTModel` subclasses rsl_rl's ``MLPModel`` for its interface (observation groups, the optional
empirical normalisation, the Gaussian distribution and its std, the rollout hooks) and replaces the MLP by
:class:`BodyTransformer`; ``as_jit()`` and ``as_onnx()`` return export modules over the concatenated
observation, as ``MLPModel``'s do. Importing this module imports torch and rsl_rl: rsl_rl's
``resolve_class`` loads it from the ``train_cfg`` of :func:`qwm_newton.learning.ppo.config.rsl_rl_train_cfg`.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn as nn
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization, HiddenState
from rsl_rl.utils import resolve_class, resolve_nn_activation, unpad_trajectories
from tensordict import TensorDict

from qwm_newton.robots import template as T
from qwm_newton.sim.observation import OBS_GROUPS, obs_channels

NUM_OBS = sum(size for _, size in OBS_GROUPS)
"""Proprioceptive channels at the start of the model's input (48); anything after them joins the base token."""
NUM_NODES = 1 + T.NUM_JOINTS
"""Tokens: the base and the 12 joints."""
BASE_GROUPS: tuple[str, ...] = ("lin_vel", "ang_vel", "gravity", "command")
"""Observation groups of the base node."""
JOINT_GROUPS: tuple[str, ...] = ("joint_pos", "joint_vel", "action")
"""Observation groups with one channel per joint (in :data:`qwm_newton.robots.template.JOINT_NAMES` order)."""
READOUTS: tuple[str, ...] = ("joints", "pool")
"""``joints``: one output per joint token (the actor); ``pool``: the mean token to ``output_dim`` values (the critic)."""


def node_parents() -> tuple[int, ...]:
    """Parent node of every node (-1 for the base): node 1 + j is joint j; a joint's parent is the joint whose
    child body is its parent body, or the base for a hip abduction joint (:func:`qwm_newton.robots.template.joint_links`)."""
    links = T.joint_links()
    child_node = {T.BASE_NAME: 0, **{child: 1 + j for j, (_, _, child) in enumerate(links)}}
    return (-1, *(child_node[parent] for _, parent, _ in links))


def attention_mask() -> torch.Tensor:
    """``[13, 13]`` bool, True where node ``i`` may attend to node ``k``: ``i == k`` or one is the other's parent."""
    mask = torch.eye(NUM_NODES, dtype=torch.bool)
    for node, parent in enumerate(node_parents()):
        if parent >= 0:
            mask[node, parent] = mask[parent, node] = True
    return mask


def node_features(extra_dim: int = 0) -> tuple[tuple[int, ...], ...]:
    """Input channels of every node, in token order: the base's (its groups, then the ``extra_dim`` channels
    after the 48 proprioceptive ones), then joint j's (its position, velocity and last action)."""
    base = [c for g in BASE_GROUPS for c in range(*obs_channels(g))] + list(range(NUM_OBS, NUM_OBS + extra_dim))
    joints = [tuple(obs_channels(g)[0] + j for g in JOINT_GROUPS) for j in range(T.NUM_JOINTS)]
    return (tuple(base), *joints)


class NodeTokenizer(nn.Module):
    """Per-node linear embeddings of the flat input ``[B, 48 + extra]`` to tokens ``[B, 13, embed_dim]``."""

    def __init__(self, extra_dim: int, embed_dim: int) -> None:
        super().__init__()
        features = node_features(extra_dim)
        self.register_buffer("base_index", torch.tensor(features[0], dtype=torch.long), persistent=False)
        self.register_buffer("joint_index", torch.tensor(features[1:], dtype=torch.long), persistent=False)
        self.base = nn.Linear(len(features[0]), embed_dim)
        per_joint = len(JOINT_GROUPS)
        # one nn.Linear(per_joint, embed_dim) per joint, as a batch: weight [12, 3, D], bias [12, D]
        self.joint_weight = nn.Parameter(torch.empty(T.NUM_JOINTS, per_joint, embed_dim))
        self.joint_bias = nn.Parameter(torch.empty(T.NUM_JOINTS, embed_dim))
        bound = 1.0 / math.sqrt(per_joint)  # nn.Linear's default initialisation
        nn.init.uniform_(self.joint_weight, -bound, bound)
        nn.init.uniform_(self.joint_bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        base = self.base(x[:, self.base_index]).unsqueeze(1)  # [B, 1, D]
        joints = x[:, self.joint_index]  # [B, 12, 3]
        joints = torch.matmul(joints.unsqueeze(-2), self.joint_weight).squeeze(-2) + self.joint_bias  # [B, 12, D]
        return torch.cat([base, joints], dim=1)


class BoTLayer(nn.Module):
    """PyTorch's post-norm ``TransformerEncoderLayer`` (no dropout), with an optional additive attention mask."""

    def __init__(self, embed_dim: int, num_heads: int, feedforward_dim: int, activation: str, masked: bool) -> None:
        super().__init__()
        self.masked = masked
        """Whether the kinematic-graph mask restricts this layer's attention."""
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.feedforward = nn.Sequential(
            nn.Linear(embed_dim, feedforward_dim), resolve_nn_activation(activation), nn.Linear(feedforward_dim, embed_dim)
        )
        self.norm2 = nn.LayerNorm(embed_dim)

    def forward(self, x: torch.Tensor, mask_bias: torch.Tensor) -> torch.Tensor:
        nodes, width = x.shape[1], x.shape[2]
        qkv = self.qkv(x).reshape(-1, nodes, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # [B, heads, nodes, head_dim]
        scores = torch.matmul(q, k.transpose(-2, -1)) * self.scale
        if self.masked:
            scores = scores + mask_bias
        attended = torch.matmul(torch.softmax(scores, dim=-1), v).transpose(1, 2).reshape(-1, nodes, width)
        x = self.norm1(x + self.proj(attended))
        return self.norm2(x + self.feedforward(x))


class BodyTransformer(nn.Module):
    """Tokenizer, learned node embedding, the layers (:class:`BoTLayer`) and a readout: ``[B, 48 + extra]`` to
    ``[B, 12]`` (``joints``, one value per joint token) or ``[B, output_dim]`` (``pool``)."""

    def __init__(
        self,
        extra_dim: int,
        output_dim: int,
        readout: str,
        embed_dim: int,
        num_heads: int,
        feedforward_dim: int,
        masked_layers: tuple[bool, ...] | list[bool],
        activation: str,
    ) -> None:
        super().__init__()
        if readout not in READOUTS:
            raise ValueError(f"unknown BoT readout '{readout}' (known: {', '.join(READOUTS)})")
        if readout == "joints" and output_dim != T.NUM_JOINTS:
            raise ValueError(f"the joint readout gives one output per joint ({T.NUM_JOINTS}), not {output_dim}")
        if embed_dim % num_heads:
            raise ValueError(f"num_heads {num_heads} does not divide embed_dim {embed_dim}")
        if not masked_layers:
            raise ValueError("a Body Transformer needs at least one layer")
        self.readout = readout
        self.tokenizer = NodeTokenizer(extra_dim, embed_dim)
        self.node_embedding = nn.Parameter(torch.zeros(NUM_NODES, embed_dim))
        self.layers = nn.ModuleList(
            BoTLayer(embed_dim, num_heads, feedforward_dim, activation, bool(masked)) for masked in masked_layers
        )
        bias = torch.zeros(NUM_NODES, NUM_NODES).masked_fill(~attention_mask(), float("-inf"))
        self.register_buffer("mask_bias", bias, persistent=False)
        self.head = nn.Linear(embed_dim, 1 if readout == "joints" else output_dim)
        # the paper's Transformer._init_weights: node embedding and every nn.Linear of the layers N(0, 0.02^2) with
        # zero biases; the attention's input projection is a bare parameter in PyTorch's MultiheadAttention,
        # which that function skips, so it keeps MultiheadAttention's Xavier-uniform weights and zero biases
        nn.init.normal_(self.node_embedding, std=0.02)
        for layer in self.layers:
            for module in (layer.proj, layer.feedforward[0], layer.feedforward[2]):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
            nn.init.xavier_uniform_(layer.qkv.weight)
            nn.init.zeros_(layer.qkv.bias)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """The last layer's tokens ``[B, 13, embed_dim]``."""
        h = self.tokenizer(x) + self.node_embedding
        for layer in self.layers:
            h = layer(h, self.mask_bias)
        return h

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.tokens(x)
        if self.readout == "joints":
            return self.head(h[:, 1:, :]).squeeze(-1)
        return self.head(h.mean(dim=1))


class BoTModel(MLPModel):
    """rsl_rl model whose network is a :class:`BodyTransformer` (the module docstring says which variant).

    Constructed by rsl_rl as every model is, ``BoTModel(obs, obs_groups, obs_set, output_dim, **cfg)``; the
    concatenated groups must start with the 48-dim proprioceptive observation (``policy`` or ``critic``);
    channels after it (mu) join the base token. The interface is ``MLPModel``'s: ``forward(obs,
    stochastic_output=...)``, the distribution's mean, std, entropy, log-probabilities and KL, and
    ``update_normalization``; the actor's distribution must be one output per joint (rsl_rl's
    ``GaussianDistribution``, std ``scalar`` or ``log``).
    """

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        readout: str = "joints",
        embed_dim: int = 64,
        num_heads: int = 2,
        feedforward_dim: int = 128,
        masked_layers: tuple[bool, ...] | list[bool] = (True, False) * 4,
        activation: str = "relu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
    ) -> None:
        # MLPModel.__init__ would build an MLP; this builds the same attributes around a Body Transformer
        nn.Module.__init__(self)
        self.obs_groups, self.obs_dim = self._get_obs_dim(obs, obs_groups, obs_set)
        if self.obs_dim < NUM_OBS:
            raise ValueError(f"a BoT model reads the {NUM_OBS}-dim observation first; groups {self.obs_groups} give {self.obs_dim}")
        self.obs_normalization = obs_normalization
        self.obs_normalizer = EmpiricalNormalization(self.obs_dim) if obs_normalization else nn.Identity()
        if distribution_cfg is not None:
            dist_class, dist_cfg = resolve_class(distribution_cfg)
            self.distribution = dist_class(output_dim, **dist_cfg)
            net_output_dim = self.distribution.input_dim
            if not isinstance(net_output_dim, int):
                raise ValueError(f"a BoT model needs a distribution with one parameter per output (got input_dim {net_output_dim})")
        else:
            self.distribution = None
            net_output_dim = output_dim
        self.body = BodyTransformer(
            self.obs_dim - NUM_OBS, net_output_dim, readout, embed_dim, num_heads, feedforward_dim, masked_layers, activation
        )
        """The network (in ``MLPModel`` the ``mlp``)."""

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: HiddenState = None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        """``MLPModel.forward`` with the Body Transformer: the distribution's sample if ``stochastic_output``
        (and a distribution), else the deterministic output (the Gaussian's mean)."""
        obs = unpad_trajectories(obs, masks) if masks is not None else obs
        out = self.body(self.get_latent(obs, masks, hidden_state))
        if self.distribution is not None:
            if stochastic_output:
                self.distribution.update(out)
                return self.distribution.sample()
            return self.distribution.deterministic_output(out)
        return out

    def as_jit(self) -> nn.Module:
        """A TorchScript-compatible deterministic copy over the concatenated observation (``torch.jit.script`` or ``trace``)."""
        return _ExportBoTModel(self)

    def as_onnx(self, verbose: bool) -> nn.Module:
        """A deterministic copy for ``torch.onnx.export`` with rsl_rl's ``get_dummy_inputs`` and I/O names."""
        return _OnnxBoTModel(self, verbose)


class _ExportBoTModel(nn.Module):
    """Deterministic :class:`BoTModel` on the pre-concatenated observation ``[B, obs_dim]`` (rsl_rl's ``_TorchMLPModel``)."""

    def __init__(self, model: BoTModel) -> None:
        super().__init__()
        self.obs_normalizer = copy.deepcopy(model.obs_normalizer)
        self.body = copy.deepcopy(model.body)
        if model.distribution is not None:
            self.deterministic_output = model.distribution.as_deterministic_output_module()
        else:
            self.deterministic_output = nn.Identity()
        self.input_size = model.obs_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.deterministic_output(self.body(self.obs_normalizer(x)))

    @torch.jit.export
    def reset(self) -> None:
        """No recurrent state (rsl_rl's exported models all have it)."""
        pass


class _OnnxBoTModel(_ExportBoTModel):
    """:class:`_ExportBoTModel` with what rsl_rl's ``export_policy_to_onnx`` reads (rsl_rl's ``_OnnxMLPModel``)."""

    is_recurrent: bool = False

    def __init__(self, model: BoTModel, verbose: bool) -> None:
        super().__init__(model)
        self.verbose = verbose

    def get_dummy_inputs(self) -> tuple[torch.Tensor]:
        """Zero observation at batch 1."""
        return (torch.zeros(1, self.input_size),)

    @property
    def input_names(self) -> list[str]:
        return ["obs"]

    @property
    def output_names(self) -> list[str]:
        return ["actions"]
