"""Screen variants of one detector's config on the development split, the way a detector's defaults
are chosen here: never on test rollouts.

    python scripts/screen_detector.py -d failguard_plus -c can/low_dim -c square/low_dim --seeds 2 \
        -v default -v phase=phase:1.0 -v nodrop=dropout:0.0,phase:1.0

Each variant is the profile's config of the detector with the variant's changes (`name=key:value,...`;
values are TOML literals). It is fitted on the test split's training successes (the fit is cached,
as in every protocol), calibrated on its calibration successes, and scored by the detection
protocol's own `evaluate` on the dev split's test rollouts (`fgbench run --split dev` collects
them: seeds 50000+). Rows go to results/<profile>-dev/screen.csv with their config and provenance;
the summary prints the pooled and within-condition AUROC (mean over seeds) and the fit time per
variant and cell, beside the dev split's detection rows of the other detectors, if any.
"""

from __future__ import annotations

import argparse
import json
import tomllib

import numpy as np
import pandas as pd

from fgbench.profile import PROFILES, Profile
from fgbench.protocols.common import MIN_CLASS_COUNT, collect_sets
from fgbench.protocols.detection import evaluate_grid
from fgbench.provenance import provenance
from fgbench.results import read_table, results_dir, upsert_rows

KEY = ["detector", "variant", "task", "modality", "seed"]


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, changes = text.partition("=")
    config = {}
    for item in filter(None, changes.split(",")):
        key, sep, value = item.partition(":")
        if not sep:
            raise SystemExit(f"variant {text!r}: write each change as key:value (e.g. phase:1.0)")
        config[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
    return name.strip(), config


def summarise(rows: list[dict]) -> dict:
    """Pooled AUROC, the mean within-condition AUROC over sufficient pools, and the fit time."""
    by = {(r["pool"], r["metric"]): r for r in rows}
    within = [r["value"] for r in rows if r["pool"].endswith("_within") and r["metric"] == "auroc"
              and min(r.get("n_fail", 0), r.get("n_success", 0)) >= MIN_CLASS_COUNT]
    return {"pooled_auroc": by.get(("pooled", "auroc"), {}).get("value", np.nan),
            "pooled_auprc": by.get(("pooled", "auprc"), {}).get("value", np.nan),
            "within_auroc": float(np.mean(within)) if within else np.nan, "within_pools": len(within),
            "fit_seconds": by.get(("all", "fit_seconds"), {}).get("value", np.nan)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-d", "--detector", required=True)
    ap.add_argument("-c", "--cell", action="append", required=True, help="task/modality, repeatable")
    ap.add_argument("-v", "--variant", action="append", required=True, help="name=key:value,... (repeatable)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()

    base: Profile = PROFILES.get(args.profile).with_overrides(split="dev")
    base.apply_sim()
    variants = dict(parse_variant(v) for v in args.variant)
    out = results_dir() / base.results_name / "screen.csv"
    prov = provenance()
    for task, _, modality in (c.partition("/") for c in args.cell):
        sets = collect_sets(task, modality, base, workers=args.workers)
        jobs, names = [], []
        for name, changes in variants.items():
            config = {**base.detector_config.get(args.detector, {}), **changes}
            profile = base.with_overrides(detector_config={**base.detector_config, args.detector: config})
            jobs += [(args.detector, seed, profile) for seed in range(args.seeds)]
            names += [(name, changes)] * args.seeds
        results = evaluate_grid(task, modality, sets, jobs, workers=args.workers, log=print)
        rows = []
        for (name, changes), (_, seed, _), evaluation in zip(names, jobs, results):
            rows.append({"detector": args.detector, "variant": name, "changes": json.dumps(changes, sort_keys=True),
                         "task": task, "modality": modality, "seed": seed, **summarise(evaluation),
                         "detector_config": evaluation[0]["detector_config"], **prov})
        upsert_rows(out, rows, key=KEY)
    df = read_table(out)
    df = df[(df.detector == args.detector) & df.variant.isin(variants)
            & df.task.isin([c.partition("/")[0] for c in args.cell])]
    table = df.groupby(["variant", "task"])[["pooled_auroc", "within_auroc", "fit_seconds"]].agg(["mean", "std"])
    print(f"\n{args.detector} on the dev split ({out}); mean and std over seeds")
    print(table.round(3).to_string())
    print("\nmean over cells:")
    print(df.groupby(["variant", "task"])[["pooled_auroc", "within_auroc"]].mean().groupby("variant").mean()
          .round(3).to_string())
    detection = results_dir() / base.results_name / "detection.csv"
    if detection.exists():
        d = read_table(detection)
        d = d[(d.pool == "pooled") & (d.metric == "auroc") & d.task.isin(df.task)]
        print("\nthe dev split's detection rows (pooled AUROC, mean over seeds):")
        print(d.groupby(["task", "detector"]).value.mean().unstack("task").round(3).to_string())


if __name__ == "__main__":
    pd.set_option("display.width", 200)
    main()
