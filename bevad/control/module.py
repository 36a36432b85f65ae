"""The controller as a TensorDict module: plan keys in, ``("action", ...)`` out, one state per stream.

Reads ``plan.path`` + ``plan.speed`` (``representation="path"``, BevAD's disentangled default) or
``plan.trajectory`` (``representation="trajectory"``, converted by PCHIP at fixed distances and a
second-order difference quotient), plus ``obs.ego.speed`` and ``is_init``; writes
``action.steer``, ``action.throttle`` and ``action.brake`` (all ``[..., 1]``).

Each stream (each element of the batch) has its own PID windows; they are cleared where
``is_init`` is True, and all of them when the batch size changes.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict_specs import keys as K
    >>> td = TensorDict({
    ...     K.PLAN_PATH: torch.stack([torch.arange(1.0, 31.0), torch.zeros(30)], -1).expand(2, 30, 2),
    ...     K.PLAN_SPEED: torch.tensor([[5.0] * 15, [0.0] * 15]),
    ...     K.OBS_EGO_SPEED: torch.tensor([[4.0], [2.0]]),
    ...     K.IS_INIT: torch.ones(2, 1, dtype=torch.bool),
    ... }, batch_size=[2])
    >>> out = PIDControl()(td)
    >>> out[K.ACTION_STEER].tolist(), out[K.ACTION_BRAKE].tolist()
    ([[0.0], [0.0]], [[0.0], [1.0]])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from bevad.control.conversions import trajectory_to_path, trajectory_to_speed
from bevad.control.pid import ControllerConfig, LateralController, LongitudinalController
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin
from tensordict_specs.keys import key_name

__all__ = ["ControlKeys", "PIDControl", "StreamController"]

REPRESENTATIONS = ("path", "trajectory")


@dataclass
class ControlKeys:
    """Keys :class:`PIDControl` reads and writes (rename with :meth:`PIDControl.set_keys`)."""

    path: tuple | str = K.PLAN_PATH
    speed: tuple | str = K.PLAN_SPEED
    trajectory: tuple | str = K.PLAN_TRAJECTORY
    ego_speed: tuple | str = K.OBS_EGO_SPEED
    is_init: tuple | str = K.IS_INIT
    steer: tuple | str = K.ACTION_STEER
    throttle: tuple | str = K.ACTION_THROTTLE
    brake: tuple | str = K.ACTION_BRAKE


class StreamController:
    """Lateral + longitudinal controller of one stream (numpy in, floats out).

    Args:
        cfg: controller gains.
        representation: ``"path"`` (path + speed) or ``"trajectory"``.
        trajectory_dt: seconds between trajectory poses (paper: 0.2 s).
    """

    def __init__(
        self,
        cfg: ControllerConfig | None = None,
        representation: str = "path",
        trajectory_dt: float = 0.2,
    ):
        if representation not in REPRESENTATIONS:
            raise ValueError(
                f"representation must be one of {REPRESENTATIONS}, got {representation!r}"
            )
        self.cfg = cfg or ControllerConfig()
        self.representation = representation
        self.trajectory_dt = float(trajectory_dt)
        self.lateral = LateralController(self.cfg)
        self.longitudinal = LongitudinalController(self.cfg)

    def reset(self) -> None:
        self.lateral.reset()
        self.longitudinal.reset()

    def step(
        self,
        speed: float,
        path: np.ndarray | None = None,
        speed_profile: np.ndarray | None = None,
        trajectory: np.ndarray | None = None,
    ) -> tuple[float, float, float]:
        """One control tick; returns ``(steer, throttle, brake)``."""
        if self.representation == "trajectory":
            if trajectory is None:
                raise ValueError("representation='trajectory' needs a trajectory [N_t, 2 or 3]")
            path, _ = trajectory_to_path(trajectory, num_points=max(len(trajectory) * 4, 30))
            speed_profile = trajectory_to_speed(trajectory, self.trajectory_dt)
        elif path is None or speed_profile is None:
            raise ValueError(
                "representation='path' needs both a path [N_p, 2] and a speed profile [N_t]"
            )
        steer = self.lateral.step(path, speed)
        throttle, brake = self.longitudinal.step(speed_profile, speed)
        # The agent's last rule: a weak brake, or one weaker than the throttle, is dropped.
        if brake < 0.05 or throttle > brake:
            brake = 0.0
        return steer, throttle, brake


class PIDControl(AcceptedKeysMixin, TensorDictModuleBase):
    """Batched closed-loop controller over plan keys (BevAD's PID pair, per stream).

    Args:
        cfg: controller gains (defaults: BevAD).
        representation: ``"path"`` reads ``plan.path`` + ``plan.speed``; ``"trajectory"`` reads
            ``plan.trajectory``.
        trajectory_dt: seconds between trajectory / speed-profile steps.

    Shapes: plan.path ``[*B, N_p, 2]``, plan.speed ``[*B, N_t]``, plan.trajectory ``[*B, N_t, 3]``,
    obs.ego.speed ``[*B, 1]``, is_init ``[*B, 1]`` (optional) -> actions ``[*B, 1]``.
    Keys: :class:`ControlKeys`, renamed with ``set_keys`` (:mod:`tensordict_specs.accepted_keys`).
    """

    _AcceptedKeys = ControlKeys

    def __init__(
        self,
        cfg: ControllerConfig | None = None,
        representation: str = "path",
        trajectory_dt: float = 0.2,
    ):
        super().__init__()
        if representation not in REPRESENTATIONS:
            raise ValueError(
                f"representation must be one of {REPRESENTATIONS}, got {representation!r}"
            )
        self.cfg = cfg or ControllerConfig()
        self.representation = representation
        self.trajectory_dt = float(trajectory_dt)
        self.streams: list[StreamController] = []
        self._init_keys()

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        plan = [k.trajectory] if self.representation == "trajectory" else [k.path, k.speed]
        self.in_keys = [*plan, k.ego_speed]
        self.out_keys = [k.steer, k.throttle, k.brake]

    def reset(self) -> None:
        """Forget every stream's state (the next call starts fresh)."""
        self.streams = []

    def _read(self, td: TensorDictBase, key, n: int, trailing: int) -> np.ndarray:
        if key not in td.keys(include_nested=True):
            raise KeyError(
                f"PIDControl: missing key {key_name(key)!r} (representation={self.representation!r}); "
                f"present: {sorted(key_name(k) for k in td.keys(True, True))}"
            )
        value = td.get(key).detach().to("cpu", torch.float64)
        expected = value.shape[len(td.batch_size) :]
        if len(expected) != trailing:
            raise ValueError(
                f"PIDControl: {key_name(key)} has shape {list(value.shape)} for batch "
                f"{list(td.batch_size)}; expected {trailing} trailing dim(s)"
            )
        return value.reshape(n, *expected).numpy()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        batch = tuple(tensordict.batch_size)
        n = int(np.prod(batch)) if batch else 1
        if len(self.streams) != n:
            self.streams = [
                StreamController(self.cfg, self.representation, self.trajectory_dt)
                for _ in range(n)
            ]
        speed = self._read(tensordict, k.ego_speed, n, 1)[:, 0]
        if k.is_init in tensordict.keys(include_nested=True):
            init = tensordict.get(k.is_init).reshape(n, -1).any(-1).cpu().numpy()
            for i in np.flatnonzero(init):
                self.streams[i].reset()
        if self.representation == "trajectory":
            traj = self._read(tensordict, k.trajectory, n, 2)
            inputs = [{"trajectory": traj[i]} for i in range(n)]
        else:
            path = self._read(tensordict, k.path, n, 2)
            prof = self._read(tensordict, k.speed, n, 1)
            inputs = [{"path": path[i], "speed_profile": prof[i]} for i in range(n)]
        actions = np.array(
            [self.streams[i].step(float(speed[i]), **inputs[i]) for i in range(n)], dtype=np.float32
        )
        ref = tensordict.get(k.ego_speed)
        out = torch.as_tensor(actions, device=ref.device).reshape(*batch, 3)
        tensordict.set(k.steer, out[..., 0:1].clone())
        tensordict.set(k.throttle, out[..., 1:2].clone())
        tensordict.set(k.brake, out[..., 2:3].clone())
        return tensordict
