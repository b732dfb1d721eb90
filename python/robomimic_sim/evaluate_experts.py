"""The scripted experts' own success rates on the evaluation (test) seeds, as diffusion_policy's runner.

    python -m robomimic_sim.evaluate_experts --tasks lift,can,square,transport --styles ph,mh \
        --episodes 50 --seed 100000 --out docs/results/robomimic_experts

For every (task, style) it runs the expert on seeds seed .. seed+episodes-1 with the task's maximum
steps (`envs.TASKS`: diffusion_policy's configs, 400 for ph / 500 for mh on Lift, Can and Square, 700
on Transport); an episode succeeds if `_check_success()` holds at any step (it stops there). Each
run writes OUT/<task>_<style>.json:

    {"task", "style", "seeds": [...], "success": [bool, ...], "lengths": [...], "success_rate",
     "max_steps", "cpu": lscpu model name, ...}

Resumable: a run whose JSON exists is skipped (never redone); episodes of an unfinished run are kept
in OUT/<task>_<style>.partial.jsonl and not rerun, and that file is removed when the run's JSON is
written. Progress goes to stderr, one line per episode.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from . import envs, experts


def cpu_model():
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or "unknown"


def max_steps_for(task, style):
    return envs.TASKS[task]["max_steps_mh" if style == "mh" else "max_steps"]


def _load_partial(path, seeds):
    done = {}
    if os.path.exists(path):
        with open(path) as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    break  # a torn last line from an interrupted run
                if r["seed"] in seeds:
                    done[r["seed"]] = r
    return done


def evaluate(task, style, seeds, out_dir, cpu, argv_line):
    path = os.path.join(out_dir, f"{task}_{style}.json")
    if os.path.exists(path):
        print(f"evaluate_experts: {path} exists, skipping {task} {style}", file=sys.stderr, flush=True)
        return None
    part = os.path.join(out_dir, f"{task}_{style}.partial.jsonl")
    done = _load_partial(part, set(seeds))
    max_steps = max_steps_for(task, style)
    env = None
    t0 = time.time()
    with open(part, "a") as fh:
        for k, s in enumerate(seeds):
            if s in done:
                continue
            if env is None:
                env = envs.Env(task, seed=s)
            t1 = time.time()
            ok, n, ex = experts.run_episode(env, task, s, style, max_steps)
            r = {"seed": s, "success": bool(ok), "length": int(n), "phase": str(getattr(ex, "phase", "")),
                 "wall_s": round(time.time() - t1, 2)}
            done[s] = r
            fh.write(json.dumps(r) + "\n")
            fh.flush()
            n_ok = sum(done[x]["success"] for x in seeds if x in done)
            print(f"evaluate_experts: {task} {style} seed {s}: success={ok} len={n} phase={r['phase']} "
                  f"({r['wall_s']:.1f}s) [{len(done)}/{len(seeds)}, {n_ok} ok]", file=sys.stderr, flush=True)
    if env is not None:
        env.close()
    rows = [done[s] for s in seeds]
    succ = [r["success"] for r in rows]
    lens = [r["length"] for r in rows]
    ok_lens = [n for n, o in zip(lens, succ) if o]
    res = {"task": task, "style": style, "seeds": list(seeds), "success": succ, "lengths": lens,
           "success_rate": float(np.mean(succ)), "successes": int(sum(succ)), "episodes": len(seeds),
           "max_steps": max_steps, "cpu": cpu,
           "len_success_mean": round(float(np.mean(ok_lens)), 1) if ok_lens else None,
           "len_success_min": int(min(ok_lens)) if ok_lens else None,
           "len_success_max": int(max(ok_lens)) if ok_lens else None,
           "final_phase": [r["phase"] for r in rows],
           "wall_s_this_invocation": round(time.time() - t0, 1),
           "command": argv_line}
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(res, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)
    os.remove(part)
    print(f"evaluate_experts: {task} {style}: {res['successes']}/{len(seeds)} -> {path}", file=sys.stderr, flush=True)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="lift,can,square,transport")
    ap.add_argument("--styles", default="ph,mh")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=100000, help="first test seed (diffusion_policy: 100000)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    tasks = [t for t in a.tasks.split(",") if t]
    styles = [s for s in a.styles.split(",") if s]
    for t in tasks:
        if t not in envs.TASKS:
            ap.error(f"unknown task {t!r} (one of {sorted(envs.TASKS)})")
    for s in styles:
        if s not in ("ph", "mh"):
            ap.error(f"unknown style {s!r} (ph or mh)")
    os.makedirs(a.out, exist_ok=True)
    cpu = cpu_model()
    argv_line = "python -m robomimic_sim.evaluate_experts " + " ".join(
        [f"--tasks {a.tasks}", f"--styles {a.styles}", f"--episodes {a.episodes}", f"--seed {a.seed}",
         f"--out {a.out}"])
    seeds = list(range(a.seed, a.seed + a.episodes))
    summary = []
    for t in tasks:
        for s in styles:
            evaluate(t, s, seeds, a.out, cpu, argv_line)
            with open(os.path.join(a.out, f"{t}_{s}.json")) as fh:
                r = json.load(fh)
            summary.append({k: r[k] for k in ("task", "style", "successes", "episodes", "success_rate",
                                              "len_success_mean", "max_steps")})
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
