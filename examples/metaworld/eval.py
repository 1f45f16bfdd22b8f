#!/usr/bin/env python
"""Evaluates a policy served by `avavla serve` on Meta-World MT10 tasks, through openpi's own
client (`openpi_client.websocket_client_policy.WebsocketClientPolicy`), on held-out seeds.

For each task and K episodes: the episode's env is made from its seed (from --seed-start,
default 10000: never a training seed), the observation is built exactly as record.py recorded
it (mwcommon: the cameras the server reads, `observation/<camera>` in its observation map,
the same flip of `corner`, the same image size, the same state: end-effector position +
gripper opening),
the server is queried, and the first --replan actions of the returned chunk (default: all of
it) are executed open loop; the episode stops at success or after --max-steps steps.

Episodes: one websocket connection serves all of them; each episode's first observation
carries `"reset": true` and every observation its `"episode_id"` (task/seed), avavla's
episode convention (docs/serving.md), so the recurrent state starts afresh every episode.

Prints per-task success with 95 % Wilson intervals and the mean over tasks, the latency per
chunk, and writes all of it (and every episode) as JSON to --out.

  .venv/bin/python eval.py --port 8000 --tasks mt10 --episodes-per-task 20 --out out/eval_full.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import mwcommon as mw  # sets MUJOCO_GL before mujoco is imported
import numpy as np
from openpi_client import websocket_client_policy

STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"


def connect(host: str, port: int, timeout_s: float) -> websocket_client_policy.WebsocketClientPolicy:
    """openpi-client 0.1.2 connects once and raises if the server is not up yet: retry."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        except (OSError, ConnectionError) as e:
            if time.monotonic() > deadline:
                raise SystemExit(f"no policy server at ws://{host}:{port} after {timeout_s:.0f} s: {e}")
            time.sleep(0.5)


def served_cameras(meta: dict) -> list[str]:
    """The cameras the server reads, from its image keys (`observation/<camera>`, the
    observation map's `images`), in its order."""
    keys = meta.get("image_keys") or [mw.request_key(c) for c in mw.DEFAULT_CAMERAS]
    cameras = [k.removeprefix("observation/") for k in keys]
    if any(mw.request_key(c) != k or c not in mw.CAMERAS for c, k in zip(cameras, keys)):
        raise SystemExit(f"the server reads images {keys}; expected observation/<camera> with cameras of "
                         f"{list(mw.CAMERAS)}: start it with --observation-map examples/metaworld/"
                         f"serve_observation_map.json (or the map run.sh writes for its CAMERAS)")
    return cameras


def observation(images: list[np.ndarray], cameras: list[str], state: np.ndarray, prompt: str) -> dict:
    obs = {mw.request_key(c): img for c, img in zip(cameras, images)}
    obs[STATE_KEY] = np.asarray(state, np.float32)
    obs[PROMPT_KEY] = prompt
    return obs


def run_episode(client, task: str, seed: int, args, chunk_len: int, cameras: list[str]) -> dict:
    env, obs = mw.make_env(task, seed)
    renderer = mw.FastRenderer(env, args.image_size, cameras)
    prompt = mw.INSTRUCTIONS[task]
    episode_id = f"{task}/{seed}"
    replan = chunk_len if args.replan <= 0 else min(args.replan, chunk_len)
    steps, success, latencies_ms, server_ms = 0, False, [], []
    try:
        while steps < args.max_steps and not success:
            request = observation(renderer.images(), cameras, mw.state_of(obs), prompt)
            request["episode_id"] = episode_id
            request["reset"] = steps == 0  # the first query of the episode starts a new episode
            t0 = time.perf_counter()
            response = client.infer(request)
            latencies_ms.append((time.perf_counter() - t0) * 1e3)
            timing = response.get("server_timing", {}) if isinstance(response, dict) else {}
            if "infer_ms" in timing:
                server_ms.append(float(timing["infer_ms"]))
            chunk = mw.env_action(np.asarray(response["actions"]))
            if chunk.ndim != 2:
                raise SystemExit(f"expected an action chunk (L, D), got shape {chunk.shape}")
            for action in chunk[:replan]:
                obs, _, _, truncated, info = env.step(action)
                steps += 1
                if info["success"]:
                    success = True
                    break
                if truncated or steps >= args.max_steps:
                    break
    finally:
        renderer.close()
        env.close()
    return {"task": task, "seed": seed, "success": success, "steps": steps,
            "queries": len(latencies_ms), "latency_ms": latencies_ms, "server_infer_ms": server_ms}


def summarise(episodes: list[dict], tasks: list[str]) -> dict:
    per_task = {}
    for task in tasks:
        eps = [e for e in episodes if e["task"] == task]
        k = sum(e["success"] for e in eps)
        lo, hi = mw.wilson(k, len(eps))
        per_task[task] = {"successes": k, "episodes": len(eps), "success_rate": k / max(len(eps), 1),
                          "wilson95": [lo, hi], "mean_steps": float(np.mean([e["steps"] for e in eps]))}
    n = sum(t["episodes"] for t in per_task.values())
    k = sum(t["successes"] for t in per_task.values())
    lo, hi = mw.wilson(k, n)
    lat = np.array([x for e in episodes for x in e["latency_ms"]], dtype=np.float64)
    srv = np.array([x for e in episodes for x in e["server_infer_ms"]], dtype=np.float64)

    def stats(a):
        if a.size == 0:
            return None
        return {"n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
                "p95": float(np.percentile(a, 95)), "min": float(a.min()), "max": float(a.max())}

    return {"per_task": per_task,
            "mean_success_rate": float(np.mean([t["success_rate"] for t in per_task.values()])),
            "pooled": {"successes": k, "episodes": n, "wilson95": [lo, hi]},
            "latency_per_chunk_ms": stats(lat), "server_infer_ms": stats(srv)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--tasks", default="mt10", help="`mt10` or a comma-separated list of MT10 task names")
    ap.add_argument("--episodes-per-task", type=int, default=10, help="K: episodes per task")
    ap.add_argument("--seed-start", type=int, default=mw.EVAL_SEED_START,
                    help=f"first evaluation seed (>= {mw.EVAL_SEED_START}: disjoint from the training seeds)")
    ap.add_argument("--image-size", type=int, default=64, help="camera image side, px: the recorded one")
    ap.add_argument("--replan", type=int, default=0,
                    help="actions of each chunk executed before the next query (0: the whole chunk)")
    ap.add_argument("--max-steps", type=int, default=mw.MAX_PATH_LENGTH, help="step limit per episode")
    ap.add_argument("--connect-timeout", type=float, default=120.0, help="seconds to wait for the server")
    ap.add_argument("--label", default="", help="a name for this run in the JSON (e.g. the variant)")
    ap.add_argument("--out", type=Path, required=True, help="results JSON")
    args = ap.parse_args()

    tasks = mw.parse_tasks(args.tasks)
    if args.seed_start < mw.EVAL_SEED_START:
        raise SystemExit(f"--seed-start {args.seed_start} overlaps the training seeds (< {mw.EVAL_SEED_START})")
    if args.max_steps > mw.MAX_PATH_LENGTH:
        raise SystemExit(f"--max-steps is at most metaworld's {mw.MAX_PATH_LENGTH}")
    client = connect(args.host, args.port, args.connect_timeout)
    meta = client.get_server_metadata()
    proprio_dim = int(meta.get("proprio_dim", len(mw.STATE_NAMES)))
    if proprio_dim != len(mw.STATE_NAMES):
        raise SystemExit(f"the served model's proprio_dim is {proprio_dim}; the recorded state has "
                         f"{len(mw.STATE_NAMES)} dimensions ({', '.join(mw.STATE_NAMES)})")
    chunk_len = int(meta.get("action_chunk", 8))
    cameras = served_cameras(meta)
    if meta.get("state_key", STATE_KEY) != STATE_KEY:
        raise SystemExit(f"the server reads the state from {meta.get('state_key')}, not {STATE_KEY}: "
                         f"start it with --observation-map examples/metaworld/serve_observation_map.json")
    if meta.get("image_size") not in (None, args.image_size):
        print(f"[eval] note: the model runs at {meta['image_size']} px; sending {args.image_size} px "
              f"(the recorded size), which the server resizes", flush=True)
    replan = chunk_len if args.replan <= 0 else min(args.replan, chunk_len)
    print(f"[eval] server: model {meta.get('model')}, chunk {chunk_len}, proprio_dim {proprio_dim}, "
          f"recurrent {meta.get('recurrent')}, cameras {cameras}; executing {replan} actions per chunk, "
          f"{len(tasks)} tasks x {args.episodes_per_task} episodes, seeds {args.seed_start}..", flush=True)

    episodes = []
    t_start = time.perf_counter()
    total = len(tasks) * args.episodes_per_task
    for task in tasks:
        for i in range(args.episodes_per_task):
            seed = args.seed_start + i
            ep = run_episode(client, task, seed, args, chunk_len, cameras)
            episodes.append(ep)
            lat = np.mean(ep["latency_ms"]) if ep["latency_ms"] else float("nan")
            print(f"[eval] {task} seed {seed}: {'success' if ep['success'] else 'failure'} after "
                  f"{ep['steps']} steps, {ep['queries']} chunks, {lat:.1f} ms/chunk | "
                  f"{len(episodes)}/{total}, {time.perf_counter() - t_start:.0f} s", flush=True)

    summary = summarise(episodes, tasks)
    wall = time.perf_counter() - t_start
    print(f"\n{'task':<26} {'success':>9} {'rate':>6}   95 % Wilson")
    for task, r in summary["per_task"].items():
        lo, hi = r["wilson95"]
        print(f"{task:<26} {r['successes']:>4}/{r['episodes']:<4} {100 * r['success_rate']:5.1f}%  "
              f"[{100 * lo:5.1f}, {100 * hi:5.1f}]")
    lo, hi = summary["pooled"]["wilson95"]
    print(f"{'mean over tasks':<26} {'':>9} {100 * summary['mean_success_rate']:5.1f}%  "
          f"(pooled {summary['pooled']['successes']}/{summary['pooled']['episodes']}: "
          f"[{100 * lo:5.1f}, {100 * hi:5.1f}])")
    if summary["latency_per_chunk_ms"]:
        l = summary["latency_per_chunk_ms"]
        s = summary["server_infer_ms"]
        print(f"latency per chunk (client round trip): mean {l['mean']:.1f} ms, median {l['median']:.1f}, "
              f"p95 {l['p95']:.1f} over {l['n']} chunks"
              + (f"; server infer mean {s['mean']:.1f} ms" if s else ""))
    result = {"label": args.label, "server": meta, "settings": {
        "tasks": tasks, "episodes_per_task": args.episodes_per_task, "seed_start": args.seed_start,
        "image_size": args.image_size, "cameras": cameras, "replan": replan, "max_steps": args.max_steps},
        **summary, "wall_s": wall, "episodes": episodes}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"[eval] wrote {args.out} ({wall:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
