"""The multi-view bin scene every task shares, and the paper's observation/action/reward interface.

Tasks subclass :class:`MVBinEnv` and add their objects (``_load_task``), their randomisation
(``_initialize_task``) and their success test (``evaluate``).
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import sapien
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

from .. import interface as itf
from .. import scene as sc
from ..robots.kuka import KukaIiwa14Gripper
from ..robots.kuka_urdf import FINGER_TRAVEL

VISUAL_OBS_MODES = ("rgb+depth", "rgbd", "rgb")
REWARD_MODES = ("sparse", "dense", "normalized_dense", "none")
"""The reward modes of every task; the first is the default (ManiSkill takes the first of
``SUPPORTED_REWARD_MODES`` when none is asked for)."""

STACK_TOL_Z = 0.012
"""A block rests on another when its centre is one edge above the lower one's to within this (m)."""
DENSE_HELD = 2.0
"""The dense reward's floor while a block is held: reach's 1 and grasp's 1."""
DENSE_PLACED = 5.0
"""Its floor once a block is placed: reach, grasp, lift, align and lower done."""
DENSE_REWARD_MAX = 7.0
"""The dense reward of a successful state: six stages worth at most 1 each, and 1 for the success."""
LIFT_MARGIN = 0.02
"""Height (m) by which a carried block's underside should clear the higher bin's walls."""
GRIP_SLACK = 0.005
"""How much closer (m) than a cube's edge the fingers of a hand that holds it may be (they sink into
it a little as they squeeze)."""


def closeness(d: torch.Tensor, scale: float = 5.0) -> torch.Tensor:
    """``1 - tanh(scale * d)``: 1 at distance ``d = 0``, falling towards 0 far away (ManiSkill's
    shaping term, with its usual scale for distances in metres)."""
    return 1 - torch.tanh(scale * d)


def over_footprint(d, half: float):
    """(...) bool: a point at offset ``d`` (..., 3) from a cube's centre lies over that cube of half
    edge ``half`` (within its footprint in x and y). ``d`` a tensor or a numpy array (the success
    tests' CPU path), the result of the same kind."""
    return (abs(d[..., 0]) < half) & (abs(d[..., 1]) < half)


def rests_on(d, half: float):
    """(...) bool: a cube whose centre is at offset ``d`` (..., 3) from a like cube's centre rests on
    top of it (over its footprint, one edge higher to within :data:`STACK_TOL_Z`); tensor or numpy."""
    return (abs(d[..., 2] - 2 * half) < STACK_TOL_Z) & over_footprint(d, half)


def episode_draws(rngs, color_counts) -> tuple[np.ndarray, list[torch.Generator]]:
    """Each env's own random numbers for one episode, from its per-env numpy RNG (``rngs[i]``, e.g.
    ManiSkill's ``_batched_episode_rng[env]``, seeded from that env's episode seed at each reset).

    Returns ``(colors, generators)``: ``colors`` (len(rngs), K) int, the colour index of each of the K
    recolourable blocks (``color_counts[k]`` colours for block ``k``), drawn first and in build order
    so that the first episode after a (re)build shows the colours the blocks were built with; and one
    CPU ``torch.Generator`` per env, seeded by the next draw of its RNG, which the episode's bin noise,
    camera noise, layout and task draws take from (:func:`~mv_maniskill.scene.rand_rows`,
    :func:`~mv_maniskill.scene.per_row_draw`). Env ``i``'s numbers depend on ``rngs[i]`` alone: the
    same episode seed gives the same scene at any batch size and position, on either backend (CPU
    generators, so the GPU's own generator never enters).
    """
    colors = np.zeros((len(rngs), len(color_counts)), dtype=np.int64)
    generators = []
    for i, rng in enumerate(rngs):
        for k, n in enumerate(color_counts):
            colors[i, k] = rng.randint(n)
        generators.append(torch.Generator(device="cpu").manual_seed(int(rng.randint(2**31))))
    return colors, generators


class MVBinEnv(BaseEnv):
    """Kuka-like arm, two bins, three uncalibrated cameras (see the package README for the layout).

    Options (keyword arguments of ``gym.make``):

    - ``cameras``: which of ``shoulder``, ``left``, ``right`` to render, in that order by default;
    - ``camera_noise``: standard deviation of the uniform noise added each episode to each camera's
      position, look-at point and up vector (nine numbers per camera); default 0.01 as in the paper;
    - ``bin_noise``: scale of the bin position noise (1.0 = the paper's ±0.025, ±0.05, ±0.05 m);
    - ``resolution``: camera width = height in pixels (default 64);
    - ``paper_action``: use the paper's action (see :mod:`mv_maniskill.interface`), which needs
      ``control_mode="pd_ee_delta_pos"`` (the default); with False the robot controller's own action
      is used. Unset, it follows the control mode: another mode named (``pd_joint_delta_pos``, as
      ManiSkill's baselines pass) gets that controller's own action, as in ManiSkill's tasks;
    - ``step_penalty`` (default :data:`mv_maniskill.interface.DEFAULT_STEP_PENALTY`) and ``max_step``
      (metres per unit of displacement action, default 0.1);
    - ``reward_mode``: ``"sparse"`` (default, the paper's reward: :meth:`compute_sparse_reward`),
      ``"dense"`` (ManiSkill-style staged shaping of every step's state, :meth:`staged_reward`),
      ``"normalized_dense"`` (the dense reward over its maximum, in [0, 1]) or ``"none"`` (zeros).
    """

    SUPPORTED_ROBOTS = ["kuka_iiwa14_gripper"]
    SUPPORTED_OBS_MODES = ("rgb+depth", "rgb", "rgbd", "state", "state_dict", "none")
    SUPPORTED_REWARD_MODES = REWARD_MODES
    agent: KukaIiwa14Gripper

    def __init__(
        self,
        *args,
        robot_uids: str = "kuka_iiwa14_gripper",
        cameras: tuple[str, ...] | list[str] = itf.CAMERAS,
        camera_noise: float = 0.01,
        bin_noise: float = 1.0,
        resolution: int = 64,
        paper_action: bool | None = None,
        step_penalty: float = itf.DEFAULT_STEP_PENALTY,
        max_step: float = itf.DEFAULT_MAX_STEP,
        control_mode: str | None = "pd_ee_delta_pos",
        enhanced_determinism: bool = True,
        **kwargs,
    ):
        if isinstance(cameras, str):
            cameras = [c for c in cameras.split(",") if c]
        itf.camera_indices(list(cameras))  # validates names
        reward_mode = kwargs.get("reward_mode")
        if reward_mode is not None and reward_mode not in self.SUPPORTED_REWARD_MODES:
            raise ValueError(
                f"unknown reward_mode {reward_mode!r}; choose one of {', '.join(self.SUPPORTED_REWARD_MODES)}"
            )
        self.cameras = tuple(cameras)
        for name, v in (
            ("camera_noise", camera_noise),
            ("bin_noise", bin_noise),
            ("step_penalty", step_penalty),
        ):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not np.isfinite(max_step) or max_step <= 0 or max_step > 0.1:
            raise ValueError(f"max_step must be in (0, 0.1] metres, got {max_step!r}")
        if not isinstance(resolution, (int, np.integer)) or not 8 <= resolution <= 1024:
            raise ValueError(f"resolution must be an integer from 8 to 1024 pixels, got {resolution!r}")
        if paper_action is None:
            paper_action = control_mode == "pd_ee_delta_pos"
        if paper_action and control_mode != "pd_ee_delta_pos":
            raise ValueError(
                f"the paper's action needs control_mode='pd_ee_delta_pos', got {control_mode!r}; leave paper_action unset (or False) for other modes"
            )
        self.camera_noise = float(camera_noise)
        self.bin_noise = float(bin_noise)
        self.resolution = int(resolution)
        self.paper_action = bool(paper_action)
        self.step_penalty = float(step_penalty)
        self.max_step = float(max_step)
        self._paper_gripper_closed = None
        self._terminate_cmd = None
        self._placement_fallback = None
        self.placement_fallbacks = None
        self._episode_generators = None
        self.block_color_idx = None
        self._home_qpos = None
        self._action_bounds = None
        self._camera_poses_pending = False
        # enhanced determinism: an unseeded reset after a seeded one draws its episode seed from the
        # seeded main RNG, so reset(seed=s); reset() is reproducible (Gymnasium's contract)
        super().__init__(
            *args,
            robot_uids=robot_uids,
            control_mode=control_mode,
            enhanced_determinism=enhanced_determinism,
            **kwargs,
        )
        if self.paper_action:
            self.single_action_space = spaces.Box(
                np.array(itf.ACTION_LOW, np.float32), np.array(itf.ACTION_HIGH, np.float32), dtype=np.float32
            )
            self._orig_single_action_space = self.single_action_space
            self.action_space = (
                self.single_action_space
                if self.num_envs == 1
                else spaces.Box(
                    np.tile(self.single_action_space.low, (self.num_envs, 1)),
                    np.tile(self.single_action_space.high, (self.num_envs, 1)),
                    dtype=np.float32,
                )
            )

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        return SimConfig(sim_freq=100, control_freq=10)

    @property
    def _default_sensor_configs(self):
        r = self.resolution
        return [
            CameraConfig(
                uid=name,
                pose=sapien.Pose(),
                width=r,
                height=r,
                fov=sc.CAMERA_SPECS[name].fov,
                near=0.05,
                far=3.0,
                mount=self.camera_mounts[name],
                shader_pack="minimal",
            )
            for name in self.cameras
        ]

    @property
    def _default_human_render_camera_configs(self):
        from mani_skill.utils import sapien_utils

        pose = sapien_utils.look_at([1.3, 0.0, 0.9], [0.45, 0.0, 0.1])
        return CameraConfig("overview", pose, 256, 256, 1.0, 0.05, 5.0, shader_pack="minimal")

    # ------------------------------------------------------------------ building
    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict):
        self._recolorable = []  # rebuilt with the scene (a reconfiguration builds new blocks)
        self._recolor_materials = []  # their render materials, per block and sub-scene
        self.floor = sc.build_floor(self.scene)
        self.bins = {name: sc.build_bin(self.scene, name) for name in ("left", "right")}
        self.camera_mounts = {name: sc.build_camera_mount(self.scene, name) for name in self.cameras}
        self._nominal_cameras = torch.tensor(sc.nominal_camera_params(self.cameras), device=self.device)
        self._load_task(options)

    def _load_task(self, options: dict) -> None:
        """Build the task's own objects."""

    def build_blocks(self, prefix: str, count: int, half: float, colors=sc.BLOCK_COLORS) -> list[Actor]:
        """``count`` cubes whose colour is drawn from ``colors`` per sub-scene, and again each episode
        (:func:`episode_draws`). One actor per sub-scene, merged, so that each env has its own material."""
        blocks = []
        for k in range(count):
            parts = []
            for i in range(self.num_envs):
                # the same draws, in the same order, as the first episode's in episode_draws
                c = colors[int(self._batched_episode_rng[i].randint(len(colors)))]
                parts.append(sc.build_block(self.scene, f"{prefix}{k}-{i}", half, c, index=k, scene_idxs=[i]))
            blocks.append(Actor.merge(parts, name=f"{prefix}{k}"))
        self._recolorable = self._recolorable + [(b, colors) for b in blocks]
        self._recolor_materials = self._recolor_materials + [sc.render_materials(b) for b in blocks]
        return blocks

    # ------------------------------------------------------------------ episodes
    def reset(self, seed=None, options=None):
        if isinstance(seed, (int, np.integer)):
            # Gymnasium's own generator, seeded as gym.Env.reset would (ManiSkill keeps its own RNGs)
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
        return super().reset(seed=seed, options=options)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        # torch.device(...) routes every torch call through a Python TorchFunctionMode (about 700 calls
        # a reset, a third of its time on one core); on the CPU the default device is the CPU anyway
        on_cpu = self.device.type == "cpu" and torch.get_default_device().type == "cpu"
        with contextlib.nullcontext() if on_cpu else torch.device(self.device):
            self._initialize_episode_on_device(env_idx, options)

    def _initialize_episode_on_device(self, env_idx: torch.Tensor, options: dict):
        b = len(env_idx)
        if self._home_qpos is None:
            self._home_qpos = torch.tensor(self.agent.keyframes["home"].qpos, dtype=torch.float32)
        self.agent.robot.set_qpos(self._home_qpos.expand(b, -1))
        sc.set_pose(self.agent.robot.root, np.zeros((b, 3), dtype=np.float32))  # robot.set_pose's own path
        # every random number of the episode comes from the env's own generator (episode_draws):
        # not from torch's global RNG, which ManiSkill seeds from env 0's episode seed alone
        recolorable = getattr(self, "_recolorable", [])
        rngs = [self._batched_episode_rng[i] for i in env_idx.tolist()]
        picks, gens = episode_draws(rngs, [len(c) for _, c in recolorable])
        if self._episode_generators is None:
            self._episode_generators = [None] * self.num_envs
        for i, g in zip(env_idx.tolist(), gens):
            self._episode_generators[i] = g
        # bins: uniform position noise per env
        if not hasattr(self, "bin_poses"):
            self.bin_poses = {n: torch.zeros(self.num_envs, 3) for n in self.bins}
        for name, actor in self.bins.items():
            p = torch.tensor(sc.BIN_CENTERS[name]) + sc.sample_bin_offsets(b, self.bin_noise, gens)
            self.bin_poses[name][env_idx] = p
            sc.set_pose(actor, p)
        # cameras: uniform noise (std camera_noise) on eye, target and up
        if not hasattr(self, "camera_params"):
            self.camera_params = self._nominal_cameras.expand(self.num_envs, -1, -1).clone()
        # noise is drawn for all of the task's cameras, whichever of them this env renders, so that
        # an episode's scene (bins, blocks, demonstrator's errors: the draws that follow) is the
        # same for every camera subset: seed i with only the shoulder view is seed i with all three
        noise = sc.camera_param_noise(b, len(itf.CAMERAS), self.camera_noise, gens)
        params = self._nominal_cameras[None] + noise[:, itf.camera_indices(self.cameras)]
        self.camera_params[env_idx] = params
        if self._obs_mode in ("state", "state_dict", "none") and not self.gpu_sim_enabled:
            # nothing renders the cameras in these modes, step by step: the mounts move when something
            # does (_get_obs_sensor_data, get_sensor_params, capture_sensor_data)
            self._camera_poses_pending = True
        else:
            self._set_camera_poses(env_idx)
        # block colours, per env and per episode. On the GPU backend this writes the same per-env
        # render materials as on the CPU (each env's block is its own actor); that the batched
        # renderer of ManiSkill 3.0.1 / SAPIEN shows a material changed after the scene was built
        # has not been checked on a GPU yet (scripts/gpu_smoke.py's colour check will tell). If it
        # does not, the GPU shows the first episode's colours (the build-time draw, which equals it)
        # for good, while block_color_idx still holds the drawn ones.
        if self.block_color_idx is None or self.block_color_idx.shape[1] != len(recolorable):
            self.block_color_idx = torch.zeros(self.num_envs, len(recolorable), dtype=torch.long)
        self.block_color_idx[env_idx] = torch.as_tensor(picks, device=self.device)
        materials = getattr(self, "_recolor_materials", [None] * len(recolorable))
        for k, ((actor, colors), mats) in enumerate(zip(recolorable, materials)):
            sc.set_actor_color(actor, np.asarray(colors, dtype=np.float32)[picks[:, k]], env_idx, mats)
        if self._paper_gripper_closed is None:
            self._paper_gripper_closed = torch.zeros(self.num_envs, dtype=torch.bool)
            self._terminate_cmd = torch.zeros(self.num_envs, dtype=torch.bool)
        self._paper_gripper_closed[env_idx] = False
        self._terminate_cmd[env_idx] = False
        if self._placement_fallback is None:
            self._placement_fallback = torch.zeros(self.num_envs, dtype=torch.bool)
            self.placement_fallbacks = torch.zeros(self.num_envs, dtype=torch.long)
        self._placement_fallback[env_idx] = False
        self._initialize_task(env_idx, options)

    def _set_camera_poses(self, env_idx: torch.Tensor) -> None:
        """Move the camera mounts of envs ``env_idx`` to the poses of their ``camera_params``: every
        camera of every env in one batched call (row by row the same numbers as one call per camera)."""
        flat = self.camera_params[env_idx].reshape(-1, 9)
        poses = sc.look_at_pose(flat[:, 0:3], flat[:, 3:6], flat[:, 6:9]).raw_pose.reshape(
            len(env_idx), -1, 7
        )
        for k, name in enumerate(self.cameras):
            self.camera_mounts[name].set_pose(Pose.create(poses[:, k]))
        self._camera_poses_pending = False

    def camera_poses_now(self) -> None:
        """Bring the camera mounts to this episode's camera poses if they still wait (the state
        observation modes move them only when a camera is rendered or its parameters are read)."""
        if self._camera_poses_pending:
            self._set_camera_poses(torch.arange(self.num_envs, device=self.device))

    def _get_obs_sensor_data(self, apply_texture_transforms: bool = True) -> dict:
        self.camera_poses_now()
        return super()._get_obs_sensor_data(apply_texture_transforms)

    def get_sensor_params(self) -> dict:
        self.camera_poses_now()
        return super().get_sensor_params()

    def capture_sensor_data(self):
        self.camera_poses_now()
        return super().capture_sensor_data()

    def _initialize_task(self, env_idx: torch.Tensor, options: dict) -> None:
        """Place the task's objects (with the env's device as torch's default device: under
        ``torch.device(self.device)`` off the CPU)."""

    # ------------------------------------------------------------------ placement
    placement_fallbacks: torch.Tensor | None
    """(N,) long: fallback layouts each env has had since the env was made (also ``info["placement_fallbacks"]``)."""

    block_color_idx: torch.Tensor | None
    """(N, K) long: this episode's colour index of each recolourable block (build order), per env."""

    def episode_generators(self, env_idx: torch.Tensor) -> list[torch.Generator]:
        """This episode's generator of each env in ``env_idx`` (:func:`episode_draws`), in that order;
        valid inside ``_initialize_episode`` / ``_initialize_task`` for the envs being reset."""
        return [self._episode_generators[i] for i in env_idx.tolist()]

    def episode_rand(self, env_idx: torch.Tensor, *shape: int) -> torch.Tensor:
        """(len(env_idx), *shape) uniform numbers in [0, 1) on the env's device, row ``i`` from env
        ``env_idx[i]``'s own generator: for a task's own episode draws."""
        return sc.rand_rows(self.episode_generators(env_idx), shape, self.device)

    def placement_draw(self, env_idx: torch.Tensor) -> sc.Draw | None:
        """Where :meth:`place_blocks` takes its random numbers for envs ``env_idx``: each env's own
        episode generator (:func:`~mv_maniskill.scene.per_row_draw`), so an env's layout depends on
        its episode seed only."""
        return sc.per_row_draw(self.episode_generators(env_idx))

    def place_blocks(
        self, bin_name: str, env_idx: torch.Tensor, half_sizes: list[float], **kwargs
    ) -> torch.Tensor:
        """(len(env_idx), n, 2) xy of square objects in bin ``bin_name`` of envs ``env_idx``
        (:func:`~mv_maniskill.scene.place_objects`; ``kwargs``: margin, wall_margin, tries, occupied).

        Never raises for a jam, since it runs inside every reset, the vector env's autoresets
        included: only the envs that jam are drawn again, and one that still jams after
        :data:`~mv_maniskill.scene.PLACEMENT_ATTEMPTS` layouts gets the fixed
        :func:`~mv_maniskill.scene.fallback_layout`, counted in ``info["placement_fallback"]`` (this
        episode) and ``info["placement_fallbacks"]`` (since the env was made).
        """
        res = sc.place_objects(
            self.bin_xy(bin_name, env_idx),
            half_sizes,
            env_idx=env_idx,
            fallback=True,
            draw=self.placement_draw(env_idx),
            **kwargs,
        )
        self._placement_fallback[env_idx] |= res.fallback
        self.placement_fallbacks[env_idx] += res.fallback.long()
        return res.xy

    def get_info(self) -> dict:
        """ManiSkill's info (elapsed steps and :meth:`evaluate`) with ``placement_fallback``, (N,) bool:
        the episode's layout is the fallback one in some bin, and ``placement_fallbacks``, (N,) long: how
        many fallback layouts each env has had."""
        info = super().get_info()
        if self._placement_fallback is not None:
            info["placement_fallback"] = self._placement_fallback.clone()
            info["placement_fallbacks"] = self.placement_fallbacks.clone()
        return info

    # ------------------------------------------------------------------ helpers for tasks
    def bin_xy(self, name: str, env_idx: torch.Tensor) -> torch.Tensor:
        return self.bin_poses[name][env_idx, :2]

    def bin_floor_z(self, name: str, env_idx: torch.Tensor) -> torch.Tensor:
        return self.bin_poses[name][env_idx, 2]

    def in_bin(self, pos, name: str, margin: float = 0.0):
        """(N,) or (N, K) bool: ``pos`` (N, 3) or (N, K, 3) lies inside the named bin's walls, above its
        floor. ``pos`` a tensor, or a numpy array (then so is the result)."""
        centre = self._like(self.bin_poses[name], pos)
        if pos.ndim == 3:
            centre = centre[:, None, :]
        d = pos - centre
        lim = sc.BIN_INNER / 2 - margin
        inside = (abs(d[..., 0]) <= lim) & (abs(d[..., 1]) <= lim)
        return inside & (d[..., 2] > -0.005) & (d[..., 2] < sc.BIN_WALL_HEIGHT + 0.3)

    @staticmethod
    def _like(t: torch.Tensor, x):
        """Tensor ``t`` as the kind of ``x``: a numpy view of it (CPU) when ``x`` is a numpy array."""
        return t.numpy() if isinstance(x, np.ndarray) else t

    def released_and_still(self, blocks: list[Actor], native: bool = False):
        """(N, K) bool: each block is not held by the gripper and is at rest (a placed block has
        settled). ``native``: on the CPU backend a numpy array."""
        lin, ang = sc.actor_speeds(blocks, native=native)
        held = self.agent.grasping(blocks, native=native)
        return ~held & (lin <= 0.05) & (ang <= 1.0)  # Actor.is_static(0.05, 1.0)

    def on_top_of(self, block: Actor, half: float) -> torch.Tensor:
        """(N, 3) where a cube of half edge ``half`` rests centred on top of ``block`` (same size)."""
        p = sc.actor_positions([block])[:, 0]
        p[:, 2] += 2 * half
        return p

    def stacked_in_bin(self, blocks: list[Actor], half: float, name: str = "left") -> torch.Tensor:
        """(N,) bool: two of ``blocks`` are in bin ``name``, one resting on its floor and one on top of it,
        the top one released (not held by the gripper) and at rest."""
        return self.stack_test(blocks, half, name)[0]

    def stack_test(
        self, blocks: list[Actor], half: float, name: str = "left"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(:meth:`stacked_in_bin`, (N, K) bool: each block is in bin ``name``), from one read of the
        blocks (on the CPU backend in numpy: the same tests, without a torch call per comparison)."""
        p = sc.actor_positions(blocks, native=True)  # (N, K, 3)
        inside = self.in_bin(p, name)
        floor = self._like(self.bin_poses[name], p)[:, None, 2]
        on_floor = abs(p[..., 2] - floor - half) < 0.01
        d = p[:, None, :, :] - p[:, :, None, :]  # d[n, i, j] = p_j - p_i
        above = rests_on(d, half)
        free = self.released_and_still(blocks, native=True)
        pair = above & (inside & on_floor)[:, :, None] & (inside & free)[:, None, :]
        stacked = pair.reshape(len(pair), -1).any(1)
        return sc.as_tensor(stacked, self.device), sc.as_tensor(inside, self.device)

    # ------------------------------------------------------------------ observation
    def gripper_closed(self) -> torch.Tensor:
        """(N,) bool: the gripper is commanded closed."""
        if self.paper_action and self._paper_gripper_closed is not None:
            return self._paper_gripper_closed.clone()
        return self.agent.gripper_closed()

    def _get_obs_agent(self):
        return dict(gripper=self.gripper_closed().float()[:, None])

    def _get_obs_extra(self, info: dict):
        if self.obs_mode in ("state", "state_dict"):
            state = self.privileged_state()
            tcp = state["tcp_pos"]
            for k, v in list(state.items()):  # as ManiSkill's own tasks do (tcp_to_obj_pos)
                if k != "tcp_pos":
                    rel = v.reshape(len(v), -1, 3) - tcp[:, None, :]
                    state[f"tcp_to_{k}"] = rel.flatten(1)
            return state
        return dict()

    def privileged_state(self) -> dict[str, torch.Tensor]:
        """The task's privileged state, ``name -> (N, k)`` positions with the tool's (``tcp_pos``) first:
        what ``obs_mode="state"`` observes (with each object's offset from the tool added), never part
        of the image observations. Each task overrides it with its objects; scripted solutions read
        the task's actors directly (``mv_maniskill.scripted.solutions``)."""
        return dict(tcp_pos=self.agent.tcp_pos)

    # ------------------------------------------------------------------ action, reward, termination
    def _paper_to_controller(self, action) -> torch.Tensor:
        cpu = not self.gpu_sim_enabled
        if cpu:  # the same float32 arithmetic in numpy: a torch call costs more than these numbers
            a = action.cpu().numpy() if isinstance(action, torch.Tensor) else np.asarray(action)
            a = a.astype(np.float32)
        else:
            a = common.to_tensor(action, device=self.device).float()
        if a.ndim == 1:
            a = a[None]
        if a.shape[-1] != itf.ACTION_DIM:
            raise ValueError(
                f"action must have {itf.ACTION_DIM} entries [dx, dy, dz, open, close, terminate], got shape {tuple(a.shape)}"
            )
        if not bool((np.isfinite(a) if cpu else torch.isfinite(a)).all()):
            raise ValueError(
                "action contains NaN or inf; every entry of [dx, dy, dz, open, close, terminate] must be finite"
            )
        if self._action_bounds is None:  # made once: four tensors a step cost more than the clipping
            bounds = (itf.ACTION_LOW, itf.ACTION_HIGH, sc.WORKSPACE_LOW, sc.WORKSPACE_HIGH)
            self._action_bounds = tuple(torch.tensor(v, device=self.device) for v in bounds)
            self._action_bounds_np = tuple(np.array(v, dtype=np.float32) for v in bounds)
        low, high, lo, hi = self._action_bounds_np if cpu else self._action_bounds
        xp_max, xp_min = (np.maximum, np.minimum) if cpu else (torch.maximum, torch.minimum)
        a = xp_max(xp_min(a, high), low)
        opn, cls, term = a[:, itf.OPEN] > 0.5, a[:, itf.CLOSE] > 0.5, a[:, itf.TERMINATE] > 0.5
        closed = self._paper_gripper_closed
        if cpu:
            closed = closed.numpy()
            closed = np.where(opn & ~cls, False, np.where(cls & ~opn, True, closed))
            self._paper_gripper_closed = torch.from_numpy(closed)
            self._terminate_cmd = torch.from_numpy(term)
            delta = a[:, :3] * self.max_step * (~term).astype(np.float32)[:, None]
            tcp = sc.link_position(self.agent.tcp, native=True)
            delta = np.maximum(np.minimum(tcp + delta, hi), lo) - tcp
            grip = np.where(closed, np.float32(-1.0), np.float32(1.0))[:, None]
            return torch.from_numpy(np.concatenate([delta, grip], axis=1))
        closed = torch.where(cls & ~opn, torch.ones_like(closed), closed)
        closed = torch.where(opn & ~cls, torch.zeros_like(closed), closed)
        self._paper_gripper_closed = closed
        self._terminate_cmd = term
        delta = a[:, :3] * self.max_step * (~term).float()[:, None]
        tcp = self.agent.tcp_pos
        delta = torch.maximum(torch.minimum(tcp + delta, hi), lo) - tcp
        grip = torch.where(closed, -1.0, 1.0)[:, None]
        return torch.cat([delta, grip], dim=1)

    time_limit: int | None = None
    """Steps after which the time limit truncates the episode. ManiSkill's TimeLimitWrapper, not the env,
    holds the limit, so ``mv_maniskill.envs`` copies it here; unset, the registered default is used."""

    @property
    def max_episode_steps(self) -> int | None:
        if self.time_limit is not None:
            return self.time_limit
        from mani_skill.utils.registration import REGISTERED_ENVS

        spec = getattr(self, "spec", None)
        reg = REGISTERED_ENVS.get(getattr(spec, "id", None))
        return reg.max_episode_steps if reg is not None else None

    def episode_ends(self) -> torch.Tensor:
        """(N,) bool: this step ends the episode (terminate command or time limit)."""
        end = (
            self._terminate_cmd.clone()
            if self.paper_action
            else torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        )
        if self.max_episode_steps is not None:
            end |= self.elapsed_steps >= self.max_episode_steps
        return end

    def compute_sparse_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """The paper's reward: 1 for a success at the end of the episode (terminate command or time
        limit), minus ``step_penalty`` every step."""
        return info["success"].float() * self.episode_ends().float() - self.step_penalty

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        """The dense reward over :data:`DENSE_REWARD_MAX`: in [0, 1], 1 for a successful state."""
        return self.compute_dense_reward(obs=obs, action=action, info=info) / DENSE_REWARD_MAX

    def staged_reward(
        self,
        info: dict,
        objs: list[Actor],
        pos: torch.Tensor,
        offset: torch.Tensor,
        aligned: torch.Tensor,
        placed: torch.Tensor,
        reach_idx: torch.Tensor,
        half: float,
    ) -> torch.Tensor:
        """(N,) dense reward of the state now, in ManiSkill's staged manner (its StackCube and
        PegInsertionSide): each stage is worth at most 1 and counts only in the states where the task
        has got that far (lift and align while a block is held, lower once it is over the target,
        release once it is placed), the stages before it then counted as done, so a state further
        along the task pays more. Tasks give their stages' tests; this combines them.

        ``objs``: the K blocks that may be moved to the target, at ``pos`` (N, K, 3); ``offset``
        (N, K, 3): each one's centre from where it goes, in the frame in which the task judges the
        placement; ``aligned`` (N, K) bool: it is over the target, close enough in x and y to go down
        onto or into it; ``placed`` (N, K) bool: it is where it goes (held or not); ``reach_idx`` (N,)
        long: the block the tool should go for while it holds none (the freest one); ``half``: the
        blocks' half edge.

        - reach, ``[0, 1]``: ``1 - tanh(5 d)`` of the distance from the tool to block ``reach_idx``;
        - grasp, 1: a block is held: both fingers push on it (``agent.grasping``) and they are at
          least its edge apart (less :data:`GRIP_SLACK`), which a cube between parallel fingers
          always is, so fingertips that jam on a block or pinch its rim do not count; reach then
          counts as done;
        - lift, ``[0, 1]``: the held block's height towards clearing both bins' walls (by
          :data:`LIFT_MARGIN`), counted in full once it is over the target;
        - align, ``[0, 1]``: ``1 - tanh(5 d)`` of its distance in x and y from the target;
        - lower, ``[0, 1]``: once aligned, ``1 - tanh(5 d)`` of its height from where it goes;
        - release, ``[0, 1]``: once placed, the mean of how far the fingers have opened past the block
          (0 while it is held) and its stillness ``1 - tanh(10 v + w)`` (ManiSkill's static reward);
        - success (``info["success"]``): :data:`DENSE_REWARD_MAX`.

        The reward is the best over the blocks, so whichever one is held or placed is followed.
        Unlike the sparse reward it pays for the state of every step, whether or not the episode
        ends there: the terminate command earns nothing (in ManiSkill's own tasks a success ends the
        episode; here only the terminate command or the time limit does, so a successful state keeps
        paying the maximum until then).
        """
        rows = torch.arange(len(pos), device=pos.device)
        reach = closeness(torch.linalg.norm(self.agent.tcp_pos - pos[rows, reach_idx], dim=-1))
        opening = self.agent.finger_opening()[:, None]
        held = self.agent.grasping(objs) & (opening >= 2 * half - GRIP_SLACK)
        floors = torch.stack([self.bin_poses[name][:, 2] for name in self.bins], dim=1)
        clear_z = floors.amax(dim=1, keepdim=True) + sc.BIN_WALL_HEIGHT + half + LIFT_MARGIN
        lift = torch.where(aligned, 1.0, closeness((clear_z - pos[..., 2]).clamp(min=0)))
        align = closeness(torch.linalg.norm(offset[..., :2], dim=-1))
        lower = aligned.float() * closeness(offset[..., 2].abs())
        carrying = DENSE_HELD + lift + align + lower
        opened = (opening - 2 * half) / (2 * FINGER_TRAVEL - 2 * half)
        released = torch.where(held, 0.0, opened.clamp(0, 1))
        lin, ang = sc.actor_speeds(objs)
        static = closeness(10 * lin + ang, scale=1.0)
        releasing = DENSE_PLACED + (released + static) / 2
        staged = torch.where(placed, releasing, torch.where(held, carrying, 0.0))
        reward = torch.maximum(reach, staged.amax(dim=1))
        return torch.where(info["success"], DENSE_REWARD_MAX, reward)

    def stacking_reward(self, info: dict, movers: list[Actor], target: Actor, half: float) -> torch.Tensor:
        """(N,) :meth:`staged_reward` of stacking one of ``movers`` on ``target`` (cubes of half edge
        ``half``): over the target is over its footprint, placed is resting on it (the test of
        :meth:`stack_test`), and the tool reaches for the freest mover."""
        p = sc.actor_positions([*movers, target])
        pos, d = p[:, :-1], p[:, :-1] - p[:, -1:]  # d: each mover's centre from the target's
        offset = d - torch.tensor([0.0, 0.0, 2 * half], device=p.device)
        reach_idx = sc.freest_block(pos, half)
        return self.staged_reward(
            info, movers, pos, offset, over_footprint(d, half), rests_on(d, half), reach_idx, half
        )

    def step(self, action):
        if self.paper_action and action is not None:
            action = self._paper_to_controller(action)
        obs, reward, _, truncated, info = super().step(action)
        terminated = self._terminate_cmd.clone() if self.paper_action else torch.zeros_like(truncated)
        return obs, reward, terminated, truncated, info
