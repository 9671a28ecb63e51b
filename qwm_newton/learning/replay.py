"""Sequence replay: one ring buffer per environment, sampled as [B, T] sequences, on a torch device.

Step layout (DreamerV3's; each :meth:`SequenceReplay.add` call stores one step per env):

* ``obs`` [N, obs_dim] float: the observation o_t;
* ``action`` [N, action_dim] float: the action the agent took at o_t (zeros on a final step);
* ``reward`` [N] float: the reward received on arriving at o_t (0 on a first step);
* ``tracking_reward`` [N] float: the velocity-tracking terms' share of ``reward`` (the env's
  ``extras["tracking_reward"]``), which the world model computes from decoded states instead of predicting
  it when :attr:`~qwm_newton.learning.world_model.config.BehaviorConfig.reward_source` says so;
* ``is_first`` [N] bool: o_t is the first observation of an episode;
* ``is_terminal`` [N] bool: o_t is a terminal state (a fall), not a time-out;
* ``is_last`` [N] bool: o_t is the final observation of an episode (terminal or time-out);
* ``robot_index`` [N] int: robot type of the env (index into the cohort);
* ``mu`` [N, mu_dim] float: morphology vector of the env;
* ``gait_phase`` [N] float, only in a replay made with ``gait_phase=True``: the phase of the policy's gait
  generator the action was taken at (:class:`~qwm_newton.learning.world_model.config.GaitConfig`; imagination
  from a replayed state continues the gait from it).

``robot_index`` and ``mu`` are properties of an env, not of a step: the replay keeps one of each
per env (in :attr:`SequenceReplay.per_env`, a sixth of the memory a per-step copy would take at
the paper's sizes) and refuses an ``add`` that changes them for an env with steps stored.
:meth:`SequenceReplay.sample` still returns them per step, broadcast over the sequence.

With auto-resetting vector envs the final observation of an episode and the first one
of the next both belong to the same simulator step: store the final one with
``add(final_step, env_ids=done_ids)`` (``is_last``, and ``is_terminal`` for falls), then the
regular step for all envs with ``is_first`` on the reset ones. If the final observation
is not available, marking ``is_first`` on the reset observation is enough for correctness.

Guarantees: a sampled sequence is always a run of consecutive steps of one env and
never straddles the seam of its ring buffer; it may span episodes, and every episode
start inside it is marked ``is_first``: the replay forces ``is_first`` on the step after an
``is_last`` step and on an env's first stored step, and ``is_last`` on terminal steps.
A sequence may begin mid-episode (the world model treats step 0 as a start).

:meth:`SequenceReplay.state_dict` saves the full buffer (every stored step of every env
plus the ring pointers), so a resumed run samples exactly what the interrupted one would. A state
saved before ``tracking_reward`` was stored (2026-12-18) loads with it zero: only a world model whose reward
head predicts the whole reward reads such a replay.
"""

from __future__ import annotations

import numpy as np
import torch

STEP_KEYS: tuple[str, ...] = (
    "obs", "action", "reward", "tracking_reward", "is_first", "is_terminal", "is_last", "robot_index", "mu"
)
"""Keys of one stored step, and of a sampled batch."""

ENV_KEYS: tuple[str, ...] = ("robot_index", "mu")
"""Keys of :data:`STEP_KEYS` that are constant per env and stored once per env."""


class SequenceReplay:
    """Per-env ring buffers of ``capacity`` steps each, sampled uniformly over all valid windows (or over each
    robot's, stratified by robot)."""

    def __init__(
        self,
        num_envs: int,
        capacity: int,
        obs_dim: int = 48,
        action_dim: int = 12,
        mu_dim: int = 10,
        device: torch.device | str = "cpu",
        gait_phase: bool = False,
    ):
        if num_envs < 1 or capacity < 1:
            raise ValueError("SequenceReplay needs num_envs >= 1 and capacity >= 1")
        self.num_envs = num_envs
        self.capacity = capacity
        self.device = torch.device(device)
        step_shapes: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "obs": ((obs_dim,), torch.float32),
            "action": ((action_dim,), torch.float32),
            "reward": ((), torch.float32),
            "tracking_reward": ((), torch.float32),
            "is_first": ((), torch.bool),
            "is_terminal": ((), torch.bool),
            "is_last": ((), torch.bool),
        }
        if gait_phase:
            step_shapes["gait_phase"] = ((), torch.float32)
        self.step_keys = STEP_KEYS + (("gait_phase",) if gait_phase else ())
        """Keys of one stored step: :data:`STEP_KEYS`, and ``gait_phase`` when the replay keeps it."""
        self.data = {
            key: torch.zeros(num_envs, capacity, *shape, dtype=dtype, device=self.device)
            for key, (shape, dtype) in step_shapes.items()
        }
        """Per-step buffers, [num_envs, capacity, ...] each."""
        self.per_env = {
            "robot_index": torch.zeros(num_envs, dtype=torch.long, device=self.device),
            "mu": torch.zeros(num_envs, mu_dim, dtype=torch.float32, device=self.device),
        }
        """Per-env values of :data:`ENV_KEYS`, [num_envs, ...] each."""
        self.head = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        """Ring index the next step of each env is written to."""
        self.count = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        """Steps currently stored per env (at most ``capacity``)."""

    def __len__(self) -> int:
        """Total steps stored over all envs."""
        return int(self.count.sum())

    def add(self, step: dict[str, torch.Tensor], env_ids: torch.Tensor | None = None) -> None:
        """Append one step to the buffers of ``env_ids`` (default: all envs, in order).

        ``step`` holds every key of :attr:`step_keys` with a leading dim of len(env_ids).
        """
        missing = [key for key in self.step_keys if key not in step]
        if missing:
            raise KeyError(f"replay step is missing {', '.join(missing)}")
        if env_ids is None:
            env_ids = torch.arange(self.num_envs, device=self.device)
        env_ids = env_ids.to(self.device).long().flatten()
        if torch.unique(env_ids).numel() != env_ids.numel():
            raise ValueError("env_ids must not repeat within one add")
        values = {}
        for key in self.step_keys:
            stored = self.per_env[key] if key in ENV_KEYS else self.data[key]
            expected = (env_ids.numel(), *stored.shape[1 if key in ENV_KEYS else 2 :])
            value = step[key].to(self.device, stored.dtype)
            if value.shape != expected:
                raise ValueError(f"replay step '{key}' has shape {tuple(value.shape)}, expected {expected}")
            values[key] = value
        holding = self.count[env_ids] > 0
        for key in ENV_KEYS:
            changed = (values[key] != self.per_env[key][env_ids]).reshape(env_ids.numel(), -1).any(dim=1)
            if bool((changed & holding).any()):
                raise ValueError(f"replay step '{key}' changes an env's {key}; the replay keeps one per env")
        for key in ENV_KEYS:
            self.per_env[key][env_ids] = values.pop(key)
        previous = (self.head[env_ids] - 1) % self.capacity
        after_last = self.data["is_last"][env_ids, previous] & holding
        values["is_first"] = values["is_first"] | after_last | ~holding
        values["is_last"] = values["is_last"] | values["is_terminal"]
        index = self.head[env_ids]
        for key, value in values.items():
            self.data[key][env_ids, index] = value
        self.head[env_ids] = (index + 1) % self.capacity
        self.count[env_ids] = torch.clamp(self.count[env_ids] + 1, max=self.capacity)

    def num_windows(self, seq_len: int) -> torch.Tensor:
        """Number of valid start positions of a ``seq_len`` window per env, [num_envs]."""
        return torch.clamp(self.count - seq_len + 1, min=0)

    def sample(
        self, batch_size: int, seq_len: int, generator: torch.Generator | None = None, by_robot: bool = False
    ) -> dict[str, torch.Tensor]:
        """``batch_size`` windows of ``seq_len`` consecutive steps, uniform over all valid windows.

        With ``by_robot`` the batch is stratified by robot: each robot with a valid window gets ``batch_size // R``
        sequences (R such robots), uniform over its own windows, and the rest of the batch is drawn uniform over all
        windows; the robots' blocks come in robot-index order. Returns every key of :attr:`step_keys` as
        [batch_size, seq_len, ...] tensors on the replay's device. Random numbers come from ``generator`` (on its
        own device).
        """
        windows = self.num_windows(seq_len)
        if int(windows.sum()) == 0:
            raise ValueError(f"no env holds {seq_len} consecutive steps yet")
        rng_device = generator.device if generator is not None else torch.device("cpu")
        weights = windows.to(rng_device, torch.float64)
        env = self._sample_envs(weights, batch_size, generator, by_robot)
        offset = torch.floor(
            torch.rand(batch_size, generator=generator, device=rng_device, dtype=torch.float64) * weights[env]
        ).long()
        env = env.to(self.device)
        offset = torch.minimum(offset.to(self.device), windows[env] - 1)
        oldest = self.head[env] - self.count[env]
        steps = torch.arange(seq_len, device=self.device)
        index = (oldest.unsqueeze(1) + offset.unsqueeze(1) + steps) % self.capacity
        rows = env.unsqueeze(1).expand(-1, seq_len)
        batch = {key: value[rows, index] for key, value in self.data.items()}
        for key, value in self.per_env.items():
            batch[key] = value[env].unsqueeze(1).expand(-1, seq_len, *value.shape[1:])
        return batch

    def _sample_envs(
        self, weights: torch.Tensor, batch_size: int, generator: torch.Generator | None, by_robot: bool
    ) -> torch.Tensor:
        """[batch_size] env of each sampled window (weights: [num_envs] windows per env, on the generator's device)."""
        if not by_robot:
            return torch.multinomial(weights, batch_size, replacement=True, generator=generator)
        robot = self.per_env["robot_index"].to(weights.device)
        robots = torch.unique(robot[weights > 0])
        per_robot = (robot.unsqueeze(0) == robots.unsqueeze(1)) * weights  # [R, num_envs]
        share = batch_size // robots.numel()
        parts = [torch.multinomial(per_robot, share, replacement=True, generator=generator).flatten()] if share else []
        rest = batch_size - share * robots.numel()
        if rest:
            parts.append(torch.multinomial(weights, rest, replacement=True, generator=generator))
        return torch.cat(parts)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The full buffer and ring pointers as tensors (``data.<key>``, ``env.<key>``, ``head``, ``count``),
        each with the env as its leading dim.

        Like :meth:`torch.nn.Module.state_dict` it returns references, not copies, so saving
        a large buffer costs no extra device memory; clone them to keep a snapshot.
        """
        state = {f"data.{key}": value for key, value in self.data.items()}
        state.update({f"env.{key}": value for key, value in self.per_env.items()})
        state["head"] = self.head
        state["count"] = self.count
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`; shapes must match this replay's."""
        expected = {f"data.{key}": value for key, value in self.data.items()}
        expected.update({f"env.{key}": value for key, value in self.per_env.items()})
        expected["head"] = self.head
        expected["count"] = self.count
        if "data.tracking_reward" not in state and "data.reward" in state:  # saved before the key existed
            state = {**state, "data.tracking_reward": torch.zeros_like(state["data.reward"])}
        missing = sorted(set(expected) - set(state))
        if missing:
            raise KeyError(f"replay state is missing {', '.join(missing)}")
        for key, target in expected.items():
            if tuple(state[key].shape) != tuple(target.shape):
                raise ValueError(
                    f"replay state '{key}' has shape {tuple(state[key].shape)}, expected {tuple(target.shape)}"
                )
            target.copy_(state[key].to(target.device, target.dtype))


def rows_for_robots(saved_robots: np.ndarray, robots: np.ndarray) -> np.ndarray | None:
    """Which saved replay row each env takes when the env -> robot layout changed (e.g. another world size).

    ``saved_robots`` [N] is the robot of each saved row, ``robots`` [N] that of each env now; the
    result ``rows`` [N] gives env ``i`` the saved row ``rows[i]`` of its own robot, pairing each
    robot's rows and envs in id order (the identity when the layouts agree). None when the robot
    counts differ and no such pairing exists.
    """
    saved_robots, robots = np.asarray(saved_robots), np.asarray(robots)
    if saved_robots.shape != robots.shape:
        return None
    rows = np.empty(robots.shape, dtype=np.int64)
    for robot in np.union1d(saved_robots, robots):
        src, dst = np.flatnonzero(saved_robots == robot), np.flatnonzero(robots == robot)
        if len(src) != len(dst):
            return None
        rows[dst] = src
    return rows
