"""How multimodal are Push-T demonstrations? For every state of a zarr replay buffer, the
demonstrations of OTHER episodes that pass through a similar state (block within --pos px and
--ang rad, agent within --agent px), and where each goes next: the direction from the agent to
the PD target --ahead steps later. A state is "multimodal" when two of those neighbours head in
directions more than 90 degrees apart.

    python python/pusht_multimodality.py ../shared/data/pusht_expert_v0.zarr

Prints one JSON line: states, states with neighbours, their median count, the share of
multimodal states, and the mean share of a state's neighbours that head more than 90 degrees
away from it. Used in docs/RESULTS.md to describe our scripted data (the paper's human
demonstrations cannot be downloaded here, so they are not measured).
"""
import argparse
import json

import numpy as np
import zarr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("zarr")
    ap.add_argument("--pos", type=float, default=15.0)
    ap.add_argument("--ang", type=float, default=0.15)
    ap.add_argument("--agent", type=float, default=20.0)
    ap.add_argument("--ahead", type=int, default=8)
    args = ap.parse_args()
    root = zarr.open(args.zarr, "r")
    state = np.asarray(root["data/state"][:], np.float64)
    action = np.asarray(root["data/action"][:], np.float64)
    ends = np.asarray(root["meta/episode_ends"][:])
    episode = np.repeat(np.arange(len(ends)), np.diff(np.concatenate([[0], ends])))
    n = len(state)
    # The direction of travel: the target `ahead` steps later, relative to the agent now.
    idx = np.minimum(np.arange(n) + args.ahead, np.concatenate([[0], ends])[episode + 1] - 1)
    d = action[idx] - state[:, :2]
    norm = np.linalg.norm(d, axis=1)
    moving = norm > 5.0
    u = d / np.maximum(norm, 1e-9)[:, None]
    ang = np.arctan2(np.sin(state[:, 4]), np.cos(state[:, 4]))
    with_nb, counts, multimodal, opposite = 0, [], 0, []
    for i in range(n):
        if not moving[i]:
            continue
        da = np.abs(np.arctan2(np.sin(ang - ang[i]), np.cos(ang - ang[i])))
        near = (np.abs(state[:, 2:4] - state[i, 2:4]).max(axis=1) < args.pos) & (da < args.ang) \
            & (np.linalg.norm(state[:, :2] - state[i, :2], axis=1) < args.agent) & (episode != episode[i]) & moving
        j = np.flatnonzero(near)
        if len(j) == 0:
            continue
        with_nb += 1
        counts.append(len(j))
        dirs = np.vstack([u[i], u[j]])
        if (dirs @ dirs.T).min() < 0.0:
            multimodal += 1
        opposite.append(float((u[j] @ u[i] < 0.0).mean()))
    print(json.dumps({"file": args.zarr, "episodes": int(len(ends)), "states": int(n), "moving_states": int(moving.sum()),
                      "with_neighbours": with_nb, "median_neighbours": float(np.median(counts)) if counts else 0,
                      "multimodal_share": multimodal / max(with_nb, 1),
                      "mean_opposite_neighbour_share": float(np.mean(opposite)) if opposite else 0.0, "criteria": vars(args)}))


if __name__ == "__main__":
    main()
