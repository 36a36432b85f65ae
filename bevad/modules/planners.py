"""Point-estimate and diffusion planners over the DiT planning head, and their TensorDict module.

Reads ``scene.tokens``, ``scene.mask``, ``scene.positions``, ``obs.command``, ``obs.ego.speed``,
``obs.route`` (with ``PlannerConfig.target_point``)
(and ``bev.features`` with the last-layer BEV attention); writes ``plan.path``, ``plan.speed``,
``plan.distance``, ``plan.trajectory``, ``plan.trajectory_valid``, the normalised groups under
``plan.normalized`` and, with the BEV attention, ``plan.aux_path``.

* :class:`PointPlanner`: learned query embeddings, one pass (paper sec. 3.3).
* :class:`DiffusionPlanner`: the noised plan embedded by an MLP per group is denoised to an x0
  prediction; inference runs :class:`~bevad.modules.ddim.DDIMScheduler` for S steps.

Determinism: under ``set_interaction_type(DETERMINISTIC)`` (tensordict) or torchrl's
``set_exploration_type(DETERMINISTIC)`` the diffusion planner starts from a *fixed-seed* Gaussian
sample (``planner.deterministic_seed``), so repeated calls give the same plan and the initial
noise still looks like a sample the model was trained on (zero noise would not). Otherwise each
call draws fresh noise from the global RNG, as the reference does.

Notation: B batch (any leading dims are flattened), N_tok tokens, D width, N_q queries.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from torch import nn

from bevad.modules.configuration_bevad import (
    PLANNERS,
    PlannerConfig,
    PlanningHeadConfig,
    SceneConfig,
    register_planner,
)
from bevad.modules.ddim import DDIMScheduler
from bevad.modules.planning_head import ConditionEmbedder, PlanningHead, WaypointDecoder
from bevad.modules.representations import (
    PlanRepresentation,
    make_representation,
    normalize_distance,
)
from tensordict_specs import keys as K
from tensordict_specs.accepted_keys import AcceptedKeysMixin
from tensordict_specs.validate import ContractError

__all__ = ["DiffusionPlanner", "PlannerModule", "PointPlanner", "SceneContext", "make_planner"]


@dataclass
class SceneContext:
    """What the planner conditions on, leading dims flattened to B.

    Args:
        tokens: ``[B, N_tok, D]``.
        mask: ``[B, N_tok]`` (True = padded).
        positions: ``[B, N_tok, D]`` or None.
        command: one-hot ``[B, N_cmd]``.
        speed: ``[B, 1]`` m/s.
        bev: ``[B, C, H, W]`` or None.
        target: ``[B, n, 2]`` route target points (ego frame, m) or None.
    """

    tokens: torch.Tensor
    mask: torch.Tensor
    positions: torch.Tensor | None
    command: torch.Tensor
    speed: torch.Tensor
    bev: torch.Tensor | None = None
    target: torch.Tensor | None = None


class OutputDecoder(nn.Module):
    """Hidden queries -> one normalised group. The path group integrates deltas (reference)."""

    def __init__(self, d_model: int, channels: int, cumulative: bool):
        super().__init__()
        self.cumulative = cumulative
        if cumulative:
            self.net = WaypointDecoder(d_model, d_model // 2, bias=False)
        else:
            self.net = nn.Sequential(
                nn.Linear(d_model, d_model // 2), nn.SiLU(), nn.Linear(d_model // 2, channels)
            )
        self.zero_output()

    def zero_output(self) -> None:
        """Zero the last linear (DiT's zero-initialised output layer)."""
        last = self.net.mlp[-1] if self.cumulative else self.net[-1]
        nn.init.zeros_(last.weight)
        if last.bias is not None:
            nn.init.zeros_(last.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, N, D]`` -> ``[B, N, c]``; a cumulative path starts at the ego (normalised x = -1)."""
        out = self.net(x)
        if self.cumulative:
            out = out + out.new_tensor([-1.0, 0.0])
        return out


class _PlannerBase(nn.Module):
    with_time = False

    def __init__(
        self,
        head: PlanningHeadConfig,
        planner: PlannerConfig,
        scene: SceneConfig,
        representation: PlanRepresentation | None = None,
    ):
        super().__init__()
        self.head_config, self.planner_config, self.scene_config = head, planner, scene
        self.representation = representation or make_representation(
            planner.representation,
            num_path_points=planner.num_path_points,
            path_spacing=planner.path_spacing,
            num_trajectory_steps=planner.num_trajectory_steps,
            trajectory_dt=planner.trajectory_dt,
            num_navsim_poses=planner.num_navsim_poses,
            navsim_dt=planner.navsim_dt,
        )
        d = head.d_model
        self.groups = dict(self.representation.groups)
        self.num_path = self.groups.get(self.representation.path_group, (0, 0))[0]
        self.cond = ConditionEmbedder(
            d,
            planner.num_commands,
            with_time=self.with_time,
            timestep_resolution=planner.timestep_resolution,
            target_scale=planner.target_point,
            target_count=planner.target_count,
        )
        self.head = PlanningHead(
            head.num_layers, d, head.num_heads, head.ffn_dim, head.dropout,
            bev_channels=scene.bev_channels, bev_attention=head.bev_attention,
            bev_heads=head.bev_heads, bev_points=head.bev_points, bev_range=scene.bev_range,
            zero_init=head.zero_init,
        )  # fmt: skip
        self.query_pos = nn.Parameter(torch.randn(1, self.representation.num_queries, d) * 0.02)
        self.decoders = nn.ModuleDict(
            {g: OutputDecoder(d, c, cumulative=(g == "path")) for g, (_, c) in self.groups.items()}
        )
        ego = head.ego_status_at_inference
        self.ego_status_at_inference = (not self.with_time) if ego is None else bool(ego)

    def _keep_ego(self, batch: int, device: torch.device) -> torch.Tensor:
        if self.training:
            return (torch.rand(batch, device=device) >= self.head_config.ego_dropout).float()
        return torch.full((batch,), float(self.ego_status_at_inference), device=device)

    def _decode(self, hidden: torch.Tensor) -> dict[str, torch.Tensor]:
        out, start = {}, 0
        for g, (n, _) in self.groups.items():
            out[g] = self.decoders[g](hidden[:, start : start + n])
            start += n
        return out

    def flatten(self, groups: dict[str, torch.Tensor]) -> torch.Tensor:
        """Groups ``{g: [B, N_g, c_g]}`` -> one ``[B, sum N_g c_g]`` vector (scheduler space)."""
        return torch.cat([groups[g].flatten(1) for g in self.groups], 1)

    def unflatten(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Inverse of :meth:`flatten`."""
        out, start = {}, 0
        for g, (n, c) in self.groups.items():
            out[g] = x[:, start : start + n * c].view(-1, n, c)
            start += n * c
        return out

    def _run_head(self, queries, ctx: SceneContext, timestep=None, cache=None):
        keep = self._keep_ego(queries.shape[0], queries.device)
        c = self.cond(ctx.command, ctx.speed, timestep, keep_ego=keep, target=ctx.target)
        hidden, aux = self.head(
            queries + self.query_pos, c, ctx.tokens, ctx.mask, ctx.positions, ctx.bev,
            self.num_path, cache=cache,
        )  # fmt: skip
        groups = self._decode(hidden)
        if self.planner_config.speed_anchor:
            groups["distance"] = groups["distance"] + self.speed_anchor(ctx.speed)
        return groups, aux

    def speed_anchor(self, speed: torch.Tensor) -> torch.Tensor:
        """Constant velocity for the first ``T0`` seconds, ``v0 * min(t, T0)``, normalised,
        ``[B, N_t, 1]`` for ``speed [B, 1]`` (``planner.speed_anchor = T0``). Added to the
        decoded distance group, it makes the network's output the change from holding the
        current speed: the start of a plan is where a fresh planner errs most in speed
        (docs/study.md 17), and what physics pins down most (at zero output the plan starts at
        constant velocity)."""
        cfg = self.planner_config
        steps = torch.arange(1, cfg.num_trajectory_steps + 1, device=speed.device)
        t = (cfg.trajectory_dt * steps.to(speed.dtype)).clamp(max=cfg.speed_anchor)
        return normalize_distance(speed.clamp(min=0.0) * t).unsqueeze(-1)  # [B, N_t, 1]


@register_planner("point")
class PointPlanner(_PlannerBase):
    """Point estimator: learned queries regress the normalised plan in one pass.

    Examples:
        >>> from bevad.modules.configuration_bevad import policy_config
        >>> cfg = policy_config("tiny", ["head.bev_attention=false"])
        >>> planner = PointPlanner(cfg.head, cfg.planner, cfg.scene).eval()
        >>> ctx = SceneContext(torch.randn(2, 9, 128), torch.zeros(2, 9, dtype=torch.bool), None,
        ...                    torch.eye(6)[:2].bool(), torch.ones(2, 1))
        >>> groups, aux = planner(ctx)
        >>> {g: tuple(v.shape) for g, v in groups.items()}
        {'path': (2, 30, 2), 'distance': (2, 15, 1)}
    """

    def __init__(self, head, planner, scene, representation=None):
        super().__init__(head, planner, scene, representation)
        self.queries = nn.Parameter(
            torch.randn(1, self.representation.num_queries, head.d_model) * 0.02
        )

    def forward(self, ctx: SceneContext):
        """Returns ``(groups {g: [B, N_g, c_g]} normalised, aux path [B, N_p, 2] or None)``."""
        b = ctx.tokens.shape[0]
        return self._run_head(self.queries.expand(b, -1, -1), ctx)


@register_planner("diffusion")
class DiffusionPlanner(_PlannerBase):
    """Diffusion planner: an x0-predicting denoiser conditioned on command, speed and step.

    Examples:
        >>> from bevad.modules.configuration_bevad import policy_config
        >>> cfg = policy_config("tiny", ["head.bev_attention=false"])
        >>> planner = DiffusionPlanner(cfg.head, cfg.planner, cfg.scene).eval()
        >>> ctx = SceneContext(torch.randn(2, 9, 128), torch.zeros(2, 9, dtype=torch.bool), None,
        ...                    torch.eye(6)[:2].bool(), torch.ones(2, 1))
        >>> groups, _ = planner.sample(ctx, num_steps=2)
        >>> tuple(groups["path"].shape), bool(groups["path"].abs().max() <= 1)
        ((2, 30, 2), True)
    """

    with_time = True

    def __init__(self, head, planner, scene, representation=None):
        super().__init__(head, planner, scene, representation)
        d = head.d_model
        self.embed = nn.ModuleDict(
            {
                g: nn.Sequential(nn.Linear(c, d), nn.Mish(), nn.Linear(d, d))
                for g, (_, c) in self.groups.items()
            }
        )
        self.scheduler = DDIMScheduler(
            planner.num_train_timesteps, planner.beta_start, planner.beta_end,
            planner.rescale_zero_terminal_snr, planner.clip_sample or None,
        )  # fmt: skip
        self.num_inference_steps = planner.num_inference_steps
        self.solver = planner.solver
        #: reuse the scene projections over the S sampling steps (off only to measure the gain)
        self.cache_scene = True

    def denoise(self, x_t: dict[str, torch.Tensor], t: torch.Tensor, ctx: SceneContext, cache=None):
        """x0 prediction ``f_theta(x_t, t, z)``: groups in, groups out (plus the aux path).

        ``cache`` (:meth:`PlanningHead.encode_scene`) skips re-projecting the scene.
        """
        queries = torch.cat([self.embed[g](x_t[g]) for g in self.groups], 1)  # [B, N_q, D]
        return self._run_head(queries, ctx, t, cache)

    def forward(self, ctx: SceneContext, x0: dict[str, torch.Tensor]):
        """Training pass: noise ``x0`` at a uniform t per sample and predict it back.

        Args:
            ctx: the scene.
            x0: normalised target groups ``{g: [B, N_g, c_g]}``.

        Returns:
            ``(x0 prediction groups, aux path or None)``.
        """
        flat = self.flatten(x0)
        t = torch.randint(
            0, self.scheduler.num_train_timesteps, (flat.shape[0],), device=flat.device
        )
        x_t = self.scheduler.add_noise(flat, torch.randn_like(flat), t)
        return self.denoise(self.unflatten(x_t), t, ctx)

    @torch.no_grad()
    def sample(
        self,
        ctx: SceneContext,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ):
        """Run the sampler for S steps (the denoiser is called S times).

        Args:
            ctx: the scene.
            num_steps: S (default: ``self.num_inference_steps``).
            noise: initial ``x_T`` ``[B, sum N_g c_g]`` (default: drawn with ``generator``).
            generator: RNG of the initial noise.

        Returns:
            ``(groups, aux path of the last call or None)``.
        """
        b = ctx.tokens.shape[0]
        size = sum(n * c for n, c in self.groups.values())
        if noise is None:
            noise = torch.randn(b, size, generator=generator).to(ctx.tokens.device)
        aux: list[torch.Tensor | None] = [None]
        # the scene's keys, values and BEV projection do not change between steps: compute once.
        cache = None
        if self.cache_scene:
            cache = self.head.encode_scene(ctx.tokens, ctx.mask, ctx.positions, ctx.bev)

        def denoiser(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            groups, aux[0] = self.denoise(self.unflatten(x_t), t, ctx, cache)
            return self.flatten(groups)

        x0 = self.scheduler.sample(
            denoiser, noise, num_steps or self.num_inference_steps, solver=self.solver
        )
        return self.unflatten(x0), aux[0]


def make_planner(head: PlanningHeadConfig, planner: PlannerConfig, scene: SceneConfig):
    """The planner ``nn.Module`` registered for ``planner.kind`` (:func:`register_planner`)."""
    return PLANNERS[planner.kind](head, planner, scene)


@dataclass
class PlannerKeys:
    """Keys :class:`PlannerModule` reads (rename with ``set_keys``); it writes the plan keys."""

    tokens: str | tuple = K.SCENE_TOKENS
    mask: str | tuple = K.SCENE_MASK
    positions: str | tuple = K.SCENE_POSITIONS
    command: str | tuple = K.OBS_COMMAND
    speed: str | tuple = K.OBS_EGO_SPEED
    bev: str | tuple = K.BEV_FEATURES
    route: str | tuple = K.OBS_ROUTE


class PlannerModule(AcceptedKeysMixin, TensorDictModuleBase):
    """TensorDict wrapper: scene + ego inputs -> plan keys, for any leading batch dims.

    In training mode, with the representation's targets present (``target.path`` and
    ``target.distance``, or ``target.trajectory``, or ``target.navsim_trajectory``; they are not
    in ``in_keys`` because inference never needs them), a diffusion planner predicts x0
    from a noised target (the loss reads ``plan.normalized``); otherwise it samples. A point
    planner always runs its one pass. Input problems raise one
    :class:`~tensordict_specs.validate.ContractError` naming each key.

    Args:
        planner: a :class:`PointPlanner` or :class:`DiffusionPlanner`.

    Keyword Args:
        use_positions: add ``scene.positions`` to the cross-attention keys. Turn off when the
            tokenizer already added them to the tokens (``SceneTokenizerConfig.add_positions``).

    Examples:
        >>> from bevad.modules.configuration_bevad import policy_config
        >>> cfg = policy_config("tiny", ["planner.kind=point"])
        >>> module = PlannerModule(make_planner(cfg.head, cfg.planner, cfg.scene)).eval()
        >>> td = TensorDict({K.SCENE_TOKENS: torch.randn(2, 3, 9, 128),
        ...                  K.SCENE_MASK: torch.zeros(2, 3, 9, dtype=torch.bool),
        ...                  K.BEV_FEATURES: torch.randn(2, 3, 64, 32, 32),
        ...                  K.OBS_COMMAND: torch.eye(6)[torch.zeros(2, 3).long()].bool(),
        ...                  K.OBS_EGO_SPEED: torch.ones(2, 3, 1)}, batch_size=[2, 3])
        >>> module(td)[K.PLAN_TRAJECTORY].shape
        torch.Size([2, 3, 15, 3])
    """

    _AcceptedKeys = PlannerKeys

    def __init__(self, planner: PointPlanner | DiffusionPlanner, *, use_positions: bool = True):
        super().__init__()
        self.planner = planner
        self.use_positions = use_positions
        self._init_keys()

    def _refresh_keys(self) -> None:
        names = (
            ["tokens", "mask"]
            + (["positions"] if self.use_positions else [])
            + [
                "command",
                "speed",
            ]
        )
        if self.planner.head.has_bev_attention:
            names.append("bev")
        if self.planner.planner_config.target_point > 0:
            names.append("route")
        rep = self.planner.representation
        # targets are read too, in training, but stay out of in_keys: inference does not need them
        # and select_subsequence(in_keys=...) should not ask for them.
        self.in_keys = [getattr(self.tensor_keys, n) for n in names]
        self.out_keys = [
            K.PLAN_PATH, K.PLAN_SPEED, K.PLAN_DISTANCE, K.PLAN_TRAJECTORY, K.PLAN_TRAJECTORY_VALID,
            *[(*K.PLAN_NORMALIZED, g) for g in self.planner.groups],
        ]  # fmt: skip
        if rep.name == "navsim":
            self.out_keys.append(K.PLAN_NAVSIM_TRAJECTORY)
        if self.planner.head.has_bev_attention:
            self.out_keys.append(K.PLAN_AUX_PATH)

    @property
    def num_inference_steps(self) -> int | None:
        """S of a diffusion planner (None for a point estimator); settable at inference."""
        return getattr(self.planner, "num_inference_steps", None)

    @num_inference_steps.setter
    def num_inference_steps(self, value: int) -> None:
        self.planner.scheduler.timesteps(value)  # validates
        self.planner.num_inference_steps = value

    def _context(self, td: TensorDictBase) -> SceneContext:
        lead = len(td.batch_size)
        d = self.planner.head_config.d_model
        problems = []
        keys = dataclasses.asdict(self.tensor_keys)
        got = {name: td.get(key, None) for name, key in keys.items()}
        reach = self.planner.planner_config.target_point
        need = ["tokens", "mask", "command", "speed"] + (
            ["bev"] if self.planner.head.has_bev_attention else []
        )
        if reach > 0:
            need.append("route")
        for name in need:
            if got[name] is None:
                hint = (
                    " (planner.target_point reads the route ahead: the closed-loop env gives it, "
                    "bevad.data.route_inputs.RouteAhead adds it to training batches)"
                    if name == "route"
                    else ""
                )
                problems.append(f"{K.key_name(keys[name])}: missing{hint}")
        tokens, mask = got["tokens"], got["mask"]
        if tokens is not None and (tokens.dim() != lead + 2 or tokens.shape[-1] != d):
            problems.append(
                f"{K.key_name(keys['tokens'])}: shape {list(tokens.shape)}, expected "
                f"[{', '.join(map(str, td.batch_size))}, N_tok, {d}]"
            )
        elif tokens is not None and mask is not None and mask.shape != tokens.shape[:-1]:
            problems.append(
                f"{K.key_name(keys['mask'])}: shape {list(mask.shape)}, expected "
                f"{list(tokens.shape[:-1])} (one flag per token)"
            )
        if mask is not None and mask.dtype != torch.bool:
            problems.append(f"{K.key_name(keys['mask'])}: dtype {mask.dtype}, expected bool")
        n_cmd = self.planner.planner_config.num_commands
        if got["command"] is not None and got["command"].shape[-1] != n_cmd:
            problems.append(
                f"{K.key_name(keys['command'])}: shape {list(got['command'].shape)}, "
                f"expected [..., {n_cmd}]"
            )
        if got["speed"] is not None and got["speed"].shape[-1] != 1:
            problems.append(
                f"{K.key_name(keys['speed'])}: shape {list(got['speed'].shape)}, expected [..., 1]"
            )
        bev = got["bev"] if self.planner.head.has_bev_attention else None
        c = self.planner.scene_config.bev_channels
        if bev is not None and (bev.dim() != lead + 3 or bev.shape[-3] != c):
            problems.append(
                f"{K.key_name(keys['bev'])}: shape {list(bev.shape)}, expected [..., {c}, H, W]"
            )
        route = got["route"] if reach > 0 else None
        count = self.planner.planner_config.target_count
        step = round(reach / count / K.ROUTE_SPACING)
        index = step * torch.arange(1, count + 1) - 1  # obs.route[k] lies (k + 1) * spacing ahead
        if route is not None and (route.dim() != lead + 2 or route.shape[-1] != 2):
            problems.append(
                f"{K.key_name(keys['route'])}: shape {list(route.shape)}, expected [..., N_r, 2]"
            )
        elif route is not None and route.shape[-2] <= index[-1]:
            problems.append(
                f"{K.key_name(keys['route'])}: {route.shape[-2]} points reach "
                f"{route.shape[-2] * K.ROUTE_SPACING:g} m, but planner.target_point = {reach:g} m"
            )
        elif route is not None and not torch.isfinite(route[..., index, :]).all():
            problems.append(f"{K.key_name(keys['route'])}: NaN or inf at the target point")
        if problems:
            raise ContractError(problems, where=type(self.planner).__name__)

        def flat(x, trailing):
            return None if x is None else x.reshape(-1, *x.shape[lead:]) if trailing else x

        positions = got["positions"] if self.use_positions else None
        return SceneContext(
            tokens=flat(tokens, True),
            mask=flat(mask, True),
            positions=flat(positions, True) if positions is not None else None,
            command=flat(got["command"], True),
            speed=flat(got["speed"], True).float(),
            bev=flat(bev, True),
            target=None if route is None else flat(route[..., index, :], True).float(),  # [B, n, 2]
        )

    def _targets(self, td: TensorDictBase) -> dict | None:
        rep = self.planner.representation
        keys = [pair[0] for pair in rep.target_keys.values()]
        if not all(td.get(k, None) is not None for k in keys):
            return None
        lead = len(td.batch_size)
        return rep.encode({k: td.get(k).reshape(-1, *td.get(k).shape[lead:]) for k in keys})

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Write the plan keys into ``td`` (and return it)."""
        ctx = self._context(td)
        planner = self.planner
        if isinstance(planner, DiffusionPlanner):
            targets = self._targets(td) if self.training else None
            if targets is not None:
                groups, aux = planner(ctx, targets)
            else:
                generator = None
                if interaction_type() == InteractionType.DETERMINISTIC:
                    generator = torch.Generator().manual_seed(
                        planner.planner_config.deterministic_seed
                    )
                groups, aux = planner.sample(ctx, generator=generator)
        else:
            groups, aux = planner(ctx)
        lead = td.batch_size
        plan = planner.representation.decode(groups)
        for key, value in plan.items():
            td.set(key, value.reshape(*lead, *value.shape[1:]))
        td.set(
            K.PLAN_NORMALIZED,
            TensorDict(
                {g: v.reshape(*lead, *v.shape[1:]) for g, v in groups.items()}, batch_size=lead
            ),
        )
        if aux is not None:
            td.set(K.PLAN_AUX_PATH, aux.reshape(*lead, *aux.shape[1:]))
        return td
