"""What record.py and eval.py share, so that the evaluation client builds every observation
exactly as the dataset recorded it: the MT10 task list (metaworld's own), one instruction per
task, how an episode's environment is made from its seed, the fast renderer and its
cameras (by default the flipped `corner` view and `gripperPOV`; `CAMERAS` lists the choices),
the state (end-effector position and
gripper opening, nothing else).

Meta-World 3.1.1's 39-D observation (`SawyerXYZEnv._get_obs`):
    [0:3]   end-effector ("hand" body) position, m          <- state[0:3]
    [3]     gripper opening: finger distance / 0.1 m, clipped to [0, 1] (1 = open)  <- state[3]
    [4:18]  object position(s) and quaternion(s), zero-padded  (privileged: never recorded)
    [18:36] the previous step's [0:18]                         (never recorded)
    [36:39] goal position (MT benchmarks: observable)          (privileged: never recorded)
"""

from __future__ import annotations

import math
import os

# Headless rendering: EGL (Mesa llvmpipe) unless the caller chose (MUJOCO_GL=osmesa works too).
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import metaworld  # noqa: E402,F401  (registers the Meta-World/* environments)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld import env_dict  # noqa: E402

# The MT10 tasks, in metaworld's order (v3 names).
MT10_TASKS: list[str] = list(env_dict.MT10_V3.keys())

# One natural-language instruction per MT10 task (the dataset's task strings and the prompt
# the evaluation client sends).
INSTRUCTIONS: dict[str, str] = {
    "reach-v3": "reach the goal position with the gripper",
    "push-v3": "push the puck to the goal position",
    "pick-place-v3": "pick up the puck and place it at the goal position",
    "door-open-v3": "open the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button down from the top",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}
assert set(INSTRUCTIONS) == set(MT10_TASKS), "metaworld's MT10 list changed"

# The cameras a recording may hold: name -> (MuJoCo camera, flipped 180 degrees). `corner`
# renders upside down and is flipped upright (as Meta-World's users do); the others render
# upright. Dataset feature `observation.images.<name>`, serve request key `observation/<name>`.
CAMERAS: dict[str, tuple[str, bool]] = {
    "corner": ("corner", True),
    "corner2": ("corner2", False),
    "corner3": ("corner3", False),
    "topview": ("topview", False),
    "behind_gripper": ("behindGripper", False),
    "gripper_pov": ("gripperPOV", False),
}
DEFAULT_CAMERAS = ["corner", "gripper_pov"]


def camera_key(name: str) -> str:
    """The dataset feature of camera `name` (LeRobot naming)."""
    return f"observation.images.{name}"


def request_key(name: str) -> str:
    """The `avavla serve` request key of camera `name` (openpi's slash naming)."""
    return f"observation/{name}"


def parse_cameras(spec: str) -> list[str]:
    """A comma-separated list of `CAMERAS` names."""
    names = [c.strip() for c in spec.split(",") if c.strip()]
    unknown = [c for c in names if c not in CAMERAS]
    if not names or unknown:
        raise SystemExit(f"unknown camera(s) {unknown or spec!r}; the choices are {list(CAMERAS)}")
    return names


# Dataset feature keys (LeRobot naming) and the avavla serve observation keys.
STATE_KEY = "observation.state"
ACTION_KEY = "action"
STATE_NAMES = ["ee_x", "ee_y", "ee_z", "gripper_opening"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]

# Seeds: each seed is one episode's configuration (object and goal positions). Training data
# uses seeds below EVAL_SEED_START, the evaluation client seeds from it on.
EVAL_SEED_START = 10_000
MAX_PATH_LENGTH = 500  # metaworld's step limit per episode


def state_of(obs: np.ndarray) -> np.ndarray:
    """What a real robot knows about itself: end-effector position (3) and gripper opening (1)."""
    return np.asarray(obs[:4], dtype=np.float32)


def env_action(action: np.ndarray) -> np.ndarray:
    """A model action (4-D: dx, dy, dz, gripper) as Meta-World takes it, clipped to [-1, 1]."""
    action = np.asarray(action, dtype=np.float32)
    if action.shape[-1] != len(ACTION_NAMES):
        raise ValueError(f"actions of {action.shape[-1]} dimensions: expected {len(ACTION_NAMES)}")
    return np.clip(action, -1.0, 1.0)


def make_env(task: str, seed: int) -> tuple[gym.Env, np.ndarray]:
    """The episode of `task` fixed by `seed`: one goal drawn from `seed` (`num_goals=1`; the
    default 50 would make every episode pick among 50 goals drawn from the same seed, and cost
    0.9 s instead of 0.3 s to make), reset with `seed`. Returns the env and the first obs."""
    # No passive env checker: it only warns that metaworld's Box spaces have equal bounds and
    # that obs lie outside them (metaworld clips its obs to a space of its own).
    env = gym.make("Meta-World/MT1", env_name=task, seed=seed, num_goals=1, disable_env_checker=True)
    obs, _ = env.reset(seed=seed)
    return env, obs


def control_fps(env: gym.Env) -> int:
    """Meta-World's control rate: frame_skip 5 x 2.5 ms = 12.5 ms, 80 Hz."""
    return int(round(1.0 / env.unwrapped.dt))


class FastRenderer:
    """`mujoco.Renderer` without MSAA, shadows, reflections or skybox: about 10x the frame rate
    of `env.render()` on a software GL. One per environment (it holds that env's model)."""

    def __init__(self, env: gym.Env, size: int, cameras: list[str]):
        self.model = env.unwrapped.model
        self.data = env.unwrapped.data
        self.cameras = [CAMERAS[c] for c in cameras]
        self.model.vis.quality.offsamples = 0  # read when the GL context is made
        self.renderer = mujoco.Renderer(self.model, size, size)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.renderer.scene.flags[flag] = 0

    def images(self) -> list[np.ndarray]:
        """The camera images (H, W, 3) uint8, in the order given, `corner` flipped upright."""
        out = []
        for cam, flip in self.cameras:
            self.renderer.update_scene(self.data, camera=cam)
            img = self.renderer.render()
            if flip:
                img = img[::-1, ::-1]
            out.append(np.ascontiguousarray(img))
        return out

    def close(self) -> None:
        self.renderer.close()


def wilson(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def parse_tasks(spec: str) -> list[str]:
    """`mt10` (all ten), or a comma-separated list of MT10 task names."""
    if spec.strip().lower() in ("mt10", "all"):
        return list(MT10_TASKS)
    tasks = [t.strip() for t in spec.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in MT10_TASKS]
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; MT10 is {MT10_TASKS}")
    return tasks
