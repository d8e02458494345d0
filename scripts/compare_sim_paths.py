"""Outcomes on both control-step paths (`--sim reference` and `--sim fast`), side by side.

    .venv/bin/python scripts/compare_sim_paths.py experts lift can square tool_hang transport
    .venv/bin/python scripts/compare_sim_paths.py policies lift can

`experts`: each task's scripted expert on the same 50 in-domain seeds (the demo seeds) on both
paths: successes, on how many seeds the first success comes at the same step, wall seconds.
`policies`: the task's default low-dim BC policy (trained or found in the cache on the path that
FGBENCH_SIM names, default fast), rolled out on in-domain seeds 0-49 on both paths.
Prints one line per (task, path) and writes the whole comparison as JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import time


def experts(tasks: list[str], n: int, workers: int) -> dict:
    from fgbench.demos import DEMO_SEED_OFFSET, run_expert_episode
    from fgbench.envs import EnvConfig
    from fgbench.parallel import run_parallel

    out = {}
    for task in tasks:
        for sim in ("reference", "fast"):
            config = EnvConfig(task, "in_domain", "low_dim", sim=sim)
            start = time.perf_counter()
            results = run_parallel(run_expert_episode, [(config, DEMO_SEED_OFFSET + i) for i in range(n)],
                                   workers=workers, description=f"expert {task} {sim}")
            out[f"{task}/{sim}"] = {
                "successes": sum(ep is not None for _, ep, _ in results),
                "first_success": [None if ep is None else int(ep.attrs["first_success_step"]) for _, ep, _ in results],
                "wall_s": round(time.perf_counter() - start, 1)}
        ref, fast = out[f"{task}/reference"], out[f"{task}/fast"]
        same = sum(a == b for a, b in zip(ref["first_success"], fast["first_success"]))
        print(f"{task}: successes {ref['successes']} / {fast['successes']} of {n} (reference / fast); same "
              f"first-success step on {same} seeds; wall {ref['wall_s']} / {fast['wall_s']} s", flush=True)
    return out


def policies(tasks: list[str], n: int, workers: int) -> dict:
    from fgbench.data import load_rollouts
    from fgbench.pipeline import ensure_policy
    from fgbench.rollout import CollectConfig, collect

    out = {}
    for task in tasks:
        policy = ensure_policy(task, "low_dim", workers=workers)
        for sim in ("reference", "fast"):
            config = CollectConfig(task, "low_dim", "in_domain", n=n, seed=0, fixed_length=False,
                                   record_frames=False, sim=sim)
            start = time.perf_counter()
            rollouts = load_rollouts(collect(policy, config, workers=workers), with_frames=False)
            out[f"{task}/{sim}"] = {"policy": str(policy), "successes": sum(r.success for r in rollouts),
                                    "wall_s": round(time.perf_counter() - start, 1)}
        print(f"{task}: policy {policy.name}: successes {out[f'{task}/reference']['successes']} / "
              f"{out[f'{task}/fast']['successes']} of {n} (reference / fast)", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=["experts", "policies"])
    parser.add_argument("tasks", nargs="+")
    parser.add_argument("--n", type=int, default=50, help="episodes per task and path")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="sim-paths.json", help="JSON file for the whole comparison")
    args = parser.parse_args()
    result = (experts if args.what == "experts" else policies)(args.tasks, args.n, args.workers)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
