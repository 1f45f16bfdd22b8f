#!/usr/bin/env python
"""Records Meta-World's scripted experts on MT10 tasks as ONE LeRobot v3.0 dataset, written
by the real lerobot (0.6.1) with video camera features at lerobot's defaults (AV1).

Per frame: the --cameras (`observation.images.<name>`; by default `corner`, the `corner`
view flipped upright, and `gripper_pov`; mwcommon.CAMERAS lists the choices), `observation.state` = end-effector position (3) + gripper
opening (1) (the obs vector's first 4 entries; never object or goal positions), `action` =
the expert's 4-D action, and the task's instruction as the frame's task string.

Every episode is one seed: seeds from --seed-start upward, below the evaluation seeds
(mwcommon.EVAL_SEED_START = 10000), so training and evaluation configurations are disjoint.
Only episodes where the expert succeeds are kept: for each task, seeds are tried in order
until --episodes-per-task succeeded (at most --max-attempts-factor times as many seeds); the
dropped ones are reported and written to OUT/meta/metaworld_recording.json.

  .venv/bin/python record.py --out out/data --tasks mt10 --episodes-per-task 50 --image-size 64
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

import mwcommon as mw  # sets MUJOCO_GL before mujoco is imported

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 (lerobot's encoder): errors only, not its banner per file
os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # no "Map:" bar per episode
import av  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

av.logging.set_level(av.logging.ERROR)
# metaworld's experts warn on every call that their gains may exceed [-1, 1] (we clip).
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")


def features(size: int, cameras: list[str]) -> dict:
    video = {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    out = {mw.camera_key(c): dict(video) for c in cameras}
    out[mw.STATE_KEY] = {"dtype": "float32", "shape": (4,), "names": mw.STATE_NAMES}
    out[mw.ACTION_KEY] = {"dtype": "float32", "shape": (4,), "names": mw.ACTION_NAMES}
    return out


def normal_priority() -> None:
    """Back to the default time-sharing policy. Run as root, lerobot's AV1 encoder (SVT-AV1
    through PyAV) leaves this thread at SCHED_FIFO priority 99 after an episode is encoded
    (seen with `ps -o cls,rtprio`): the recording then holds a whole core against every other
    job, its own renderer's threads included."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def rollout(task: str, seed: int, size: int, cameras: list[str], max_steps: int) -> tuple[bool, list[dict], float, float]:
    """One expert episode; frames (observation before each action, and the action) up to and
    including the step that succeeded. Returns (success, frames, seconds stepping and
    rendering, seconds making the env and its renderer)."""
    t0 = time.perf_counter()
    env, obs = mw.make_env(task, seed)
    renderer = mw.FastRenderer(env, size, cameras)
    policy = ENV_POLICY_MAP[task]()
    t1 = time.perf_counter()
    frames, success = [], False
    try:
        for _ in range(max_steps):
            images = renderer.images()
            state = mw.state_of(obs)
            action = np.clip(np.asarray(policy.get_action(obs), np.float32), -1.0, 1.0)
            frames.append({"images": images, "state": state, "action": action})
            obs, _, _, truncated, info = env.step(action)
            if info["success"]:
                success = True
                break
            if truncated:
                break
    finally:
        renderer.close()
        env.close()
    return success, frames, time.perf_counter() - t1, t1 - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="dataset directory (must not exist unless --overwrite)")
    ap.add_argument("--tasks", default="mt10", help="`mt10` or a comma-separated list of MT10 task names")
    ap.add_argument("--episodes-per-task", type=int, default=50, help="successful episodes kept per task")
    ap.add_argument("--seed-start", type=int, default=0, help="first training seed")
    ap.add_argument("--max-attempts-factor", type=float, default=2.0,
                    help="at most this many times --episodes-per-task seeds are tried per task")
    ap.add_argument("--image-size", type=int, default=64, help="camera image side, px")
    ap.add_argument("--cameras", default=",".join(mw.DEFAULT_CAMERAS),
                    help=f"comma-separated cameras, of {list(mw.CAMERAS)}")
    ap.add_argument("--max-steps", type=int, default=mw.MAX_PATH_LENGTH, help="step limit of an expert episode")
    ap.add_argument("--repo-id", default="avavla/metaworld-mt10", help="the dataset's repo id (metadata only)")
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = ap.parse_args()

    tasks = mw.parse_tasks(args.tasks)
    cameras = mw.parse_cameras(args.cameras)
    max_attempts = max(args.episodes_per_task, int(np.ceil(args.episodes_per_task * args.max_attempts_factor)))
    last_seed = args.seed_start + max_attempts - 1
    if args.seed_start < 0 or last_seed >= mw.EVAL_SEED_START:
        raise SystemExit(f"training seeds {args.seed_start}..{last_seed} must lie in "
                         f"[0, {mw.EVAL_SEED_START}) (the evaluation seeds start at {mw.EVAL_SEED_START})")
    if args.out.exists():
        if not args.overwrite:
            raise SystemExit(f"{args.out} exists (use --overwrite to replace it)")
        shutil.rmtree(args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    logging.getLogger().setLevel(logging.WARNING)

    probe_env, _ = mw.make_env(tasks[0], args.seed_start)
    fps = mw.control_fps(probe_env)
    probe_env.close()
    # One encoder thread and no encoding process pool: about one core in all.
    ds = LeRobotDataset.create(args.repo_id, fps=fps, features=features(args.image_size, cameras),
                               root=args.out, robot_type="sawyer", use_videos=True, encoder_threads=1,
                               # lerobot's reader default, torchcodec, needs a system FFmpeg; PyAV
                               # (its fallback) is what it would pick here anyway, without the probe.
                               video_backend="pyav")

    report = {"tasks": {}, "image_size": args.image_size, "fps": fps, "cameras": [mw.camera_key(c) for c in cameras],
              "seed_start": args.seed_start, "eval_seed_start": mw.EVAL_SEED_START}
    sim_steps = sim_s = make_s = encode_s = 0.0
    t_start = time.perf_counter()
    total_kept = total_dropped = 0
    n_goal = len(tasks) * args.episodes_per_task
    for task in tasks:
        instruction = mw.INSTRUCTIONS[task]
        kept, dropped, lengths = [], [], []
        for seed in range(args.seed_start, args.seed_start + max_attempts):
            if len(kept) == args.episodes_per_task:
                break
            success, frames, secs, secs_make = rollout(task, seed, args.image_size, cameras, args.max_steps)
            sim_steps += len(frames)
            sim_s += secs
            make_s += secs_make
            if not success:
                dropped.append(seed)
                total_dropped += 1
                print(f"[record] {task} seed {seed}: expert FAILED in {len(frames)} steps, dropped", flush=True)
                continue
            t0 = time.perf_counter()
            for f in frames:
                frame = {mw.camera_key(c): img for c, img in zip(cameras, f["images"])}
                frame[mw.STATE_KEY] = f["state"]
                frame[mw.ACTION_KEY] = f["action"]
                frame["task"] = instruction
                ds.add_frame(frame)
            ds.save_episode(parallel_encoding=False)
            normal_priority()
            encode_s += time.perf_counter() - t0
            kept.append(seed)
            lengths.append(len(frames))
            total_kept += 1
            elapsed = time.perf_counter() - t_start
            eta = elapsed / total_kept * (n_goal - total_kept)
            print(f"[record] {task} seed {seed}: {len(frames)} steps, ok | kept {total_kept}/{n_goal}, "
                  f"dropped {total_dropped} | step+render {sim_steps / max(sim_s, 1e-9):.1f} steps/s, "
                  f"{elapsed:.0f} s, eta {eta:.0f} s", flush=True)
        if len(kept) < args.episodes_per_task:
            print(f"[record] warning: {task}: only {len(kept)} of {args.episodes_per_task} episodes "
                  f"succeeded in {max_attempts} seeds", flush=True)
        report["tasks"][task] = {"instruction": instruction, "kept_seeds": kept, "dropped_seeds": dropped,
                                 "mean_length": float(np.mean(lengths)) if lengths else None}
    t0 = time.perf_counter()
    ds.finalize()
    encode_s += time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    report.update({"episodes": total_kept, "dropped": total_dropped, "frames": int(ds.meta.total_frames),
                   "step_render_steps_per_s": sim_steps / max(sim_s, 1e-9),
                   "recorded_frames_per_s": ds.meta.total_frames / max(wall, 1e-9),
                   "step_render_s": sim_s, "env_make_s": make_s, "encode_write_s": encode_s,
                   "expert_steps_incl_dropped": int(sim_steps), "wall_s": wall})
    (args.out / "meta" / "metaworld_recording.json").write_text(json.dumps(report, indent=2))
    print(f"[record] wrote {args.out}: {total_kept} episodes, {ds.meta.total_frames} frames, "
          f"{len(tasks)} tasks; dropped {total_dropped} failed expert episodes", flush=True)
    print(f"[record] expert step+render ({len(cameras)} cameras) {report['step_render_steps_per_s']:.1f} steps/s "
          f"({sim_s:.1f} s), env making {make_s:.1f} s, encode+write {encode_s:.1f} s; overall "
          f"{report['recorded_frames_per_s']:.1f} recorded frames/s, wall {wall:.1f} s", flush=True)
    return 0 if total_kept else 1


if __name__ == "__main__":
    sys.exit(main())
