"""Records reference Push-T episodes in gym-pusht (PyPI) for differential testing against ours.

    scripts/pusht-diff.sh                         # sets up the venv, records, compares
    python python/pusht_diff_record.py --kind walk --seeds 0:1000 --out runs/pusht-diff/walk

Every episode starts from `env.reset(seed=s)` and takes `--steps` actions of one kind:
- `uniform`: actions drawn uniformly in [0, 512)^2 (the agent chases far targets: fast pushes);
- `walk`: a random walk of the PD target, steps uniform in [-40, 40]^2, kept in [0, 512]^2
  (slow pushes, long contacts, pins against the walls);
- `expert`: the scripted expert (`../shared/reference/pusht_expert.py`) acting in gym-pusht;
- `policy`: a policy served by `diffpolicy serve` (`--addr`), fed diffusion_policy's 20-d
  keypoint observation, executing 8 actions per chunk.
Actions are drawn from numpy's generator seeded with (kind, seed), so a file can be remade.

Per episode `E` (the reset seed, 5 digits) the file holds, all float64:
- `E.actions` (N, 2): the actions applied (the episode may end early on success: N <= steps);
- `E.substeps` (10N + 1, 10): after the reset and after every 100 Hz physics substep,
  [agent x, y, agent vx, vy, block origin x, y, block angle, block vx, vy, w];
- `E.contacts` (K, 16): every contact pair the solver kept, per substep (after it):
  [substep, shape a, shape b, count, normal x, y, then per contact point (2): on a x, y, on b x, y,
  distance], shapes numbered walls 0-3 (gym-pusht's order), agent 4, bar 5, stem 6, in pymunk's
  order for the arbiter (the normal points from a to b), distance = the signed distance along the
  normal (negative: penetration).
Files hold `--per-file` seeds each and are skipped when they exist, so a run resumes.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

SUBSTEPS = 10


def shape_ids(u):
    """pymunk shape -> our number (walls 0-3 in creation order, agent 4, bar 5, stem 6)."""
    ids = {}
    walls = [s for s in u.space.shapes if s.body.body_type == s.body.STATIC]
    order = [((5, 506), (5, 5)), ((5, 5), (506, 5)), ((506, 5), (506, 506)), ((5, 506), (506, 506))]
    for w in walls:
        ends = (tuple(w.a), tuple(w.b))
        ids[w] = order.index(ends)
    for s in u.agent.shapes:
        ids[s] = 4
    ids[u._block_shapes[0]] = 5
    ids[u._block_shapes[1]] = 6
    return ids


def snapshot(u):
    a, b = u.agent, u.block
    return [a.position.x, a.position.y, a.velocity.x, a.velocity.y,
            b.position.x, b.position.y, b.angle, b.velocity.x, b.velocity.y, b.angular_velocity]


def contacts_of(u, ids, k):
    rows = []

    def visit(arb):
        sa, sb = arb.shapes
        ps = arb.contact_point_set
        row = [k, ids[sa], ids[sb], len(ps.points), ps.normal.x, ps.normal.y] + [0.0] * 10
        for i, p in enumerate(ps.points[:2]):
            row[6 + 5 * i: 11 + 5 * i] = [p.point_a.x, p.point_a.y, p.point_b.x, p.point_b.y, p.distance]
        rows.append(row)

    u.block.each_arbiter(visit)
    return rows


def arbiter_internals(u, ids):
    """Chipmunk's own arbiter records (cpArbiter, cpContact through pymunk's cffi), in solver order."""
    out = []

    def visit(arb):
        a = arb._arbiter
        sa, sb = arb.shapes
        contacts = []
        for i in range(a.count):
            c = a.contacts[i]
            contacts.append({"hash": int(c.hash), "jnAcc": c.jnAcc, "jBias": c.jBias, "bias": c.bias, "nMass": c.nMass,
                             "r1": [c.r1.x, c.r1.y], "r2": [c.r2.x, c.r2.y]})
        out.append({"shapes": [ids[sa], ids[sb]], "swapped": int(a.swapped), "state": int(a.state), "stamp": int(a.stamp),
                    "n": [a.n.x, a.n.y], "contacts": contacts})

    u.block.each_arbiter(visit)
    return out[::-1]


TREE_CDEF = """
typedef struct { double l, b, r, t; } BB;
struct SI { void *klass; void *bbfunc; void *staticIndex; void *dynamicIndex; };
struct Node;
struct Pair;
struct Tree { struct SI si; void *velocityFunc; void *leaves; struct Node *root; void *pooledNodes; void *pooledPairs; void *allocatedBuffers; uintptr_t stamp; };
struct Node { void *obj; BB bb; struct Node *parent; union { struct { struct Node *a, *b; }; struct { uintptr_t stamp; struct Pair *pairs; }; }; };
struct Space { int iterations; double gx, gy; double damping, idle, sleep, slop, bias; uintptr_t persistence; void *userData; uintptr_t stamp;
               double curr_dt; void *dyn, *stat, *roused, *sleeping; uintptr_t shapeIDCounter; struct Tree *staticShapes; struct Tree *dynamicShapes; };
"""


def tree_dump(u, ids):
    """The reference's dynamic BB tree (cpBBTree.c, read through cffi): an s-expression of leaves
    (shape id, stamp, fat box) in A-then-B order, as our `BBTrees::dump` writes it."""
    import cffi
    from pymunk._chipmunk_cffi import ffi as pffi
    ffi = getattr(tree_dump, "ffi", None)
    if ffi is None:
        ffi = tree_dump.ffi = cffi.FFI()
        ffi.cdef(TREE_CDEF)
    by_addr = {int(pffi.cast("uintptr_t", s._shape)): i for s, i in ids.items()}
    space = ffi.cast("struct Space *", int(pffi.cast("uintptr_t", u.space._space)))

    def node(n):
        if n.obj != ffi.NULL:
            b = n.bb
            return f"({by_addr[int(ffi.cast('uintptr_t', n.obj))]} s{int(n.stamp)} [{b.l:.17g} {b.b:.17g} {b.r:.17g} {b.t:.17g}])"
        return f"[{node(n.a)} {node(n.b)}]"

    return node(space.dynamicShapes.root), int(space.dynamicShapes.stamp)


def trace(args):
    """Prints the reference's state and arbiters for the substeps FROM..TO of one episode."""
    import gym_pusht  # noqa: F401
    from gym_pusht.envs import PushTEnv
    from safetensors.numpy import load_file
    seed, lo, hi = (int(x) for x in args.trace.split(":"))
    rec = None
    for name in sorted(os.listdir(args.out)):
        t = load_file(os.path.join(args.out, name))
        if f"{seed:05d}.actions" in t:
            rec = t[f"{seed:05d}.actions"]
    assert rec is not None, f"seed {seed} is not recorded under {args.out}"
    env = PushTEnv(obs_type="state")
    env.reset(seed=seed)
    u = env.unwrapped
    ids = shape_ids(u)
    k = [0]
    step = u.space.step

    def traced(dt):
        step(dt)
        k[0] += 1
        if lo <= k[0] <= hi:
            tree, stamp = tree_dump(u, ids)
            print(json.dumps({"substep": k[0], "tree": tree, "stamp": stamp, "state": snapshot(u), "arbiters": arbiter_internals(u, ids)}))

    u.space.step = traced
    for a in rec:
        env.step(a)
        if k[0] >= hi:
            break


class Recorder:
    """Wraps the space's step to record every substep of gym-pusht's env.step."""

    def __init__(self, u):
        self.u, self.ids = u, shape_ids(u)
        self.substeps = [snapshot(u)]
        self.contacts = contacts_of(u, self.ids, 0)
        step = u.space.step

        def recorded_step(dt):
            step(dt)
            k = len(self.substeps)
            self.substeps.append(snapshot(u))
            self.contacts.extend(contacts_of(u, self.ids, k))

        u.space.step = recorded_step


def policy_actor(addr):
    """Actions from `diffpolicy serve` at ADDR, one session per episode (the server keeps the
    observation history and the action queue), as examples/gym_pusht_eval.py runs them."""
    from diffpolicy_client import Client  # pip install ./clients/python
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
    from gym_pusht_eval import observation

    with Client(addr) as c:
        keys = {f["key"] for f in c.info()["features"]}

    def actor(env, u, seed, steps):
        with Client(addr, session=f"pusht-diff-{seed}") as client:
            client.reset()
            for t in range(steps):
                state = np.array([*u.agent.position, *u.block.position, u.block.angle])
                yield np.asarray(client.act(observation(state, keys), seed=seed * 1000 + t), np.float64)

    return actor


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kind", choices=["uniform", "walk", "expert", "policy"], required=True)
    ap.add_argument("--seeds", default="0:100", help="START:COUNT")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--per-file", type=int, default=50)
    ap.add_argument("--out", required=True)
    ap.add_argument("--expert", default=os.path.join(os.path.dirname(__file__), "..", "..", "shared", "reference"))
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--trace", metavar="SEED:FROM:TO", help="print the reference's arbiters for these substeps of a recorded episode in --out")
    args = ap.parse_args()
    if args.trace:
        return trace(args)

    import gym_pusht  # noqa: F401
    from gym_pusht.envs import PushTEnv
    from importlib.metadata import version
    from safetensors.numpy import save_file

    start, count = (int(x) for x in args.seeds.split(":"))
    os.makedirs(args.out, exist_ok=True)
    kinds = {"uniform": 1, "walk": 2, "expert": 3, "policy": 4}
    actor_policy = policy_actor(args.addr) if args.kind == "policy" else None
    if args.kind == "expert":
        sys.path.insert(0, os.path.abspath(args.expert))
        from pusht_expert import PushTExpert

    def actions_for(env, u, seed):
        rng = np.random.default_rng([kinds[args.kind], seed])
        if args.kind == "uniform":
            for _ in range(args.steps):
                yield rng.uniform(0, 512, size=2)
        elif args.kind == "walk":
            target = np.array(u.agent.position)
            for _ in range(args.steps):
                target = np.clip(target + rng.uniform(-40, 40, size=2), 0, 512)
                yield target.copy()
        elif args.kind == "expert":
            expert = PushTExpert(rng=rng)
            for _ in range(args.steps):
                state = np.array([*u.agent.position, *u.block.position, u.block.angle])
                yield np.asarray(expert.act(state), float)
        else:
            yield from actor_policy(env, u, seed, args.steps)

    env = PushTEnv(obs_type="state")
    t0, done = time.time(), 0
    for first in range(start, start + count, args.per_file):
        seeds = range(first, min(first + args.per_file, start + count))
        path = os.path.join(args.out, f"seeds-{seeds[0]:05d}-{seeds[-1]:05d}.safetensors")
        if os.path.exists(path):
            continue
        tensors = {}
        for seed in seeds:
            env.reset(seed=seed)
            u = env.unwrapped
            rec = Recorder(u)
            applied = []
            for action in actions_for(env, u, seed):
                applied.append(action)
                _, _, terminated, _, _ = env.step(action)
                if terminated:
                    break
            key = f"{seed:05d}"
            tensors[f"{key}.actions"] = np.asarray(applied, np.float64).reshape(-1, 2)
            tensors[f"{key}.substeps"] = np.asarray(rec.substeps, np.float64)
            tensors[f"{key}.contacts"] = np.asarray(rec.contacts, np.float64).reshape(-1, 16)
            done += 1
        meta = {"kind": args.kind, "steps": str(args.steps), "gym_pusht": version("gym-pusht"), "pymunk": version("pymunk"),
                "layout": "see python/pusht_diff_record.py"}
        save_file(tensors, path + ".tmp", metadata={"json": json.dumps(meta)})
        os.replace(path + ".tmp", path)
        print(f"{path}: {len(seeds)} episodes ({done} recorded, {time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
