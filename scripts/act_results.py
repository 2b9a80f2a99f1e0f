"""docs/results/act/results.json: every training of the ACT experiments with what it gave.

    python3 scripts/act_results.py DATA_DIR PUBLISHED_JSON... > docs/results/act/results.json

Reads each experiment's record as `flywheel publish` wrote it (PUBLISHED_JSON, e.g.
docs/results/act/aloha-transfer-cube/published.json: the result rows, paired
comparisons and provenance) and, from DATA_DIR/flywheel.db, each training job's
recipe and report (seed, sizes, epochs, held-out checkpoints, seconds). One entry per
trained policy (its id, the artifact hash), with every arm that ran it in any of the
experiments, on that experiment's trials: success with its interval, the share of
failures that idle, and the paired difference against the experiment's first arm on
the same draw (PIP vs base for the PIP arms; the MLP vs ACT). Experiments that reuse a
training (the stage cache) add their arms to the same entry. Only the standard
library; the database is opened read-only.
"""

import json
import sqlite3
import sys


def interval(i):
    return [round(i["lo"], 6), round(i["hi"], 6)]


def experiment_arms(db, published, entries):
    """Adds one experiment's trainings and arms to `entries` (policy id -> entry)."""
    results = published["results"]
    experiment = results["experiment_id"]
    (spec_json,) = db.execute("SELECT spec_json FROM experiments WHERE id = ?", (experiment,)).fetchone()
    spec = json.loads(spec_json)
    # An arm names its trained policy as "train:POLICY/drawK"; the results list each
    # trained policy's hash as "train POLICY/drawK".
    trained = dict(results["policies"])
    artifact_of_arm = {
        name: trained.get(policy.replace(":", " ", 1), policy)
        for name, policy in db.execute(
            "SELECT name, policy_artifact FROM arms WHERE experiment_id = ?", (experiment,)
        )
    }
    demos = []
    for kind, payload, artifact, report in db.execute(
        "SELECT kind, payload_json, output_artifact, report_json FROM jobs "
        "WHERE experiment_id = ? AND kind IN ('train', 'demos') ORDER BY id",
        (experiment,),
    ):
        payload = json.loads(payload)
        if kind == "demos":
            demos.append(payload)
        elif artifact not in entries:
            entries[artifact] = {"payload": payload, "report": json.loads(report) if report else None,
                                 "demos": demos, "arms": []}
    first_arm = results["rows"][0]["replicate"]["arm"] if results["rows"] else None
    for r in results["rows"]:
        entry = entries.get(artifact_of_arm.get(r["name"]))
        if entry is None:
            continue
        # The stored spec has each replicate's arms expanded: "act/draw0" runs the
        # policy "act/draw0", draw 0 of [train.act].
        policy, draw = next(a["policy"] for a in spec["arms"] if a["name"] == r["name"]).split("/")
        entry["policy"], entry["draw"] = policy, int(draw.removeprefix("draw"))
        s = r["summary"]
        arm = {
            "experiment": results["name"],
            "arm": r["replicate"]["arm"],
            "strategy": r["strategy"],
            "idle": spec["idle"],
            "trials_seed": spec["seed"],
            "trials": s["episodes"],
            "successes": s["successes"],
            "success": round(s["success_rate"], 6),
            "interval": interval(r["interval"]),
            "failures": s["failures"],
            "failures_idle": s["failures_idle"],
            "failures_idle_share": s["failures_idle_share"],
            "variance_idle": s["variance_idle"],
            "variance_active": s["variance_active"],
            "mean_perturbations": s["mean_perturbations"],
        }
        if r["vs_first"] is not None and r["replicate"]["arm"] != first_arm:
            v = r["vs_first"]
            arm["vs_first"] = {
                "against": first_arm,
                "pairs": v["trials"],
                "difference": round(v["difference"], 6),
                "interval": interval(v["interval"]),
                "p_value": v["p_value"],
            }
        entry["arms"].append(arm)
    return {
        "experiment": experiment,
        "name": results["name"],
        "state": results["state"],
        "trials_per_arm": results["trials_per_arm"],
        "trials_seed": spec["seed"],
        "confidence": results["confidence"],
        "machine": published.get("machine"),
        "workers": published["provenance"]["workers"],
        "pooled": results["pooled"],
    }


def entry_json(artifact, e):
    config = e["payload"]["config"]
    out = {
        "policy": e["policy"],
        "draw": e["draw"],
        "policy_id": artifact,
        "task": e["payload"]["task"],
        "model": "act" if config.get("act") else "mlp",
        "seed": config["seed"],
        "recipe": config,
        "demonstrations": {
            "episodes": sum(d["end"] - d["first"] for d in e["demos"]),
            "seed": e["demos"][0]["seed"] if e["demos"] else None,
            "pauses": e["demos"][0].get("pauses") if e["demos"] else None,
        },
    }
    report = e["report"]
    if report is not None:
        out["training"] = {
            "minutes": round(report["seconds"] / 60.0, 2),
            "selection_minutes": round(report["select_seconds"] / 60.0, 2),
            "train_samples": report["train_samples"],
            "samples_seen": report["train_samples"] * len(report["epochs"]),
            "epochs": [
                {"epoch": x["epoch"], "train_loss": x["train_loss"], "val_loss": x["val_loss"],
                 "held_out": x["select"]}
                for x in report["epochs"]
            ],
            "kept_epoch": report["selected"]["epoch"] if report.get("selected") else None,
        }
    out["arms"] = e["arms"]
    return out


def main():
    data_dir, published_paths = sys.argv[1], sys.argv[2:]
    db = sqlite3.connect(f"file:{data_dir}/flywheel.db?mode=ro", uri=True)
    entries, experiments = {}, []
    for path in published_paths:
        with open(path) as f:
            experiments.append(experiment_arms(db, json.load(f), entries))
    trainings = [entry_json(a, e) for a, e in entries.items() if "policy" in e]
    trainings.sort(key=lambda t: (t["policy"], t["draw"]))
    out = {
        "selection": "checkpoints chosen on held-out start states from their own seed stream; "
        "the idle detector's T of act-transfer-cube-t60 on trials seed 4900000 "
        "(docs/results/act/selection); never the evaluation trials",
        "rerun": "bash scripts/results.sh (its last block: both ACT specs, published, and this file)",
        "experiments": experiments,
        "trainings": trainings,
    }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
