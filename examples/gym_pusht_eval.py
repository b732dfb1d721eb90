"""Closed-loop evaluation in the reference Push-T (gym-pusht, from PyPI) against `diffpolicy serve`.

    pip install ./clients/python gym-pusht          # once, into any Python 3.9+ environment
    diffpolicy serve --checkpoint runs/.../checkpoints/latest.safetensors --listen 127.0.0.1:50051 &
    python examples/gym_pusht_eval.py --addr 127.0.0.1:50051 --out gym_pusht_eval.json

The protocol is diffusion_policy's (docs/PUSHT.md): reset seeds 100000..100049, at most 300 env
steps, episode score = the maximum reward, success = coverage > 0.95 at any step. Every episode
runs in its own thread with its own server session, so the server batches their chunks.

The observation is diffusion_policy's 20-d keypoint vector: the block's 9 keypoints in world
coordinates, R(angle)·kp + block_position, then the agent position, built here from gym-pusht's
`state` observation [agent_x, agent_y, block_x, block_y, block_angle]. A policy whose `Info`
lists `obs` (20,) gets that vector; one exported to LeRobot's layout gets
`observation.environment_state` (18,) and `observation.state` (2,).
"""
import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from importlib.metadata import version

import gymnasium as gym
import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
import numpy as np

from diffpolicy_client import Client

# diffusion_policy's block-local keypoints (PushTKeypointsEnv; data/dataset_info.json).
LOCAL_KEYPOINTS = np.array([
    [9.269786713763871, 90.04097352393619],
    [-60.983472364471474, -1.1867297607997276],
    [60.91275557727772, -1.3933642242328201],
    [-0.2705034390160016, 25.54362499146542],
    [-14.064927576212233, 122.81585355412153],
    [39.002738500170146, 32.857404276587566],
    [-39.966414424694534, 32.729655446429945],
    [-16.82434437939744, 62.86317892234989],
    [23.54146122024909, -1.7002881094626152],
])


def keypoints(state: np.ndarray) -> np.ndarray:
    """The 9 world-frame block keypoints (18 values) from gym-pusht's state observation."""
    x, y, angle = state[2], state[3], state[4]
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return (LOCAL_KEYPOINTS @ rot.T + np.array([x, y])).reshape(-1)


def observation(state: np.ndarray, keys) -> dict:
    kp, agent = keypoints(state), state[:2]
    if "obs" in keys:
        return {"obs": np.concatenate([kp, agent]).astype(np.float32)}
    return {"observation.environment_state": kp.astype(np.float32), "observation.state": agent.astype(np.float32)}


def episode(addr: str, seed: int, max_steps: int, keys) -> dict:
    env = gym.make("gym_pusht/PushT-v0", obs_type="state", max_episode_steps=max_steps)
    with Client(addr, session=f"gym-pusht-{seed}") as client:
        client.reset()
        state, info = env.reset(seed=seed)
        best, success, steps = 0.0, False, 0
        for t in range(max_steps):
            action = client.act(observation(state, keys), seed=seed * 1000 + t)
            state, reward, terminated, truncated, info = env.step(action.astype(np.float64))
            best, steps = max(best, float(reward)), t + 1
            success = success or bool(info.get("is_success", False))
            if terminated or truncated:
                break
    env.close()
    return {"seed": seed, "score": best, "success": success, "steps": steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=100000)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--workers", type=int, default=50, help="episodes run at once (one session each)")
    ap.add_argument("--out", default=None, help="write the per-episode results here (JSON)")
    args = ap.parse_args()

    with Client(args.addr) as c:
        info = c.info()
    keys = {f["key"] for f in info["features"]}
    if not ({"obs"} <= keys or {"observation.environment_state", "observation.state"} <= keys):
        raise SystemExit(f"the served policy reads {sorted(keys)}; this script sends Push-T keypoints")
    print(f"policy: {info['policy']} ({info['format']}), {info['num_inference_steps']} steps, model {info['model_hash'][:12]}")

    seeds = range(args.first_seed, args.first_seed + args.episodes)
    t0 = time.time()
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(lambda s: episode(args.addr, s, args.max_steps, keys), seeds))
    wall = time.time() - t0
    mean = float(np.mean([r["score"] for r in results]))
    rate = float(np.mean([r["success"] for r in results]))
    print(f"gym-pusht {version('gym-pusht')}: "
          f"mean score {mean:.3f}, success {rate:.0%} over {len(results)} episodes ({wall:.0f} s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"env": f"gym_pusht/PushT-v0 {version('gym-pusht')} (obs_type=state, keypoints built client-side)",
                       "seeds": [seeds.start, seeds.stop - 1], "max_steps": args.max_steps,
                       "mean_score": mean, "success_rate": rate, "wall_s": wall,
                       "server": info, "episodes": results}, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
