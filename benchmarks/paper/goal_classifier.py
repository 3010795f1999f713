"""Goals from a few example images (Visual Foresight §5.4, §8.3): the meta-learned few-shot goal
classifier against a classifier trained from scratch and a pixel-distance metric.

1. Goal examples (`vismpc dataset goals`): 40 training pairs of training objects, and 10 pairs of
   novel objects (shapes and colours held out) for evaluation, 150 random placements each.
2. CAML meta-training (`vismpc train classifier`, the `cpu` preset: 2000 meta-batches of 8 tasks).
3. Few-shot accuracy on every held-out task (pair x relation) with enough examples: adapted from
   K = 5 positives, tested on 10 other positives and 10 negatives.
4. MPC with CEM through the shipped SNA, the cost from each method, over `--tasks` tasks (full: 20
   = the 10 novel pairs x 2) in the three settings (plain, distractors, sequential); success from
   the simulator's poses. Episodes run on Ray workers and are cached one JSON line each
   (runs/cache/goal_classifier.jobs.jsonl), so a stopped run resumes.

    .venv/bin/python benchmarks/paper/goal_classifier.py [--mode quick|full] [--workers 2] [--compile]

Writes results/goal_classifier.{json,md} and docs/goal_classifier.png (K goal images of a task).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from vismpc.errors import ConfigError
from vismpc.evaluate.goal_tasks import METHODS, SETTINGS, GoalTaskRunner, few_shot_accuracy, mpc_task, row_method
from vismpc.evaluate.report import write_report
from vismpc.methods.classifier.goals import RELATIONS, GoalExamples, make_goal_examples
from vismpc.mpc import QUICK
from vismpc.parallel import parallel_imap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MODES = {"quick": {"tasks": 6, "plans": 8}, "full": {"tasks": 20, "plans": 10}}


def ensure_examples(path: Path, split: str, pairs: int, scenes: int) -> GoalExamples:
    if not path.is_file():
        make_goal_examples(split, pairs, scenes).save(path)
    return GoalExamples.load(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", choices=MODES, default="quick")
    parser.add_argument("--sna", default=str(ROOT / "assets" / "demo" / "sna-angled"))
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "goals")
    parser.add_argument("--classifier", type=Path, default=None, help="default: <data>/classifier")
    parser.add_argument("--tasks", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the SNA's core: ~2x faster CEM, equal to 1e-5, a minute to compile")
    parser.add_argument("--partial", action="store_true",
                        help="write the tables from the finished episodes only (the first tasks done in every row)")
    parser.add_argument("--skip-mpc", action="store_true", help="only the few-shot accuracy")
    parser.add_argument("--planner-rows", default="", help="also the MPC rows METHOD/VARIANT planned with our "
                        "planners (issue 41), comma-separated variants: icem (the paper's rows unchanged)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "goal_classifier")
    args = parser.parse_args()
    variants = [v for v in args.planner_rows.split(",") if v]
    rows_run = [*METHODS, *(f"{m}/{v}" for v in variants for m in METHODS)]
    try:
        for r in rows_run:
            row_method(r, QUICK)
    except ConfigError as e:
        parser.error(str(e))
    start = time.time()
    mode = MODES[args.mode]
    n_tasks = args.tasks or mode["tasks"]
    train_path, eval_path = args.data / "train.npz", args.data / "eval.npz"
    ensure_examples(train_path, "train", 40, 150)
    evaluation = ensure_examples(eval_path, "eval", 10, 150)
    classifier = args.classifier or args.data / "classifier"
    if not (classifier / "model.safetensors").is_file():
        from vismpc.api import train_method

        train_method("classifier", train_path, classifier)
    meta = json.loads((classifier / "meta.json").read_text())
    accuracy = cached_accuracy(Path("runs/cache") / args.out.with_suffix(".fewshot.json").name, evaluation,
                               eval_path, classifier, args.seed)
    report = {"mode": args.mode, "seed": args.seed, "k": 5, "few_shot_accuracy": accuracy,
              "classifier": {"path": str(classifier), "training": meta.get("training", {}).get("summary"),
                             "metrics": meta.get("metrics")},
              "machine": f"{os.cpu_count()}-core CPU", "mpc": {},
              "command": ".venv/bin/python benchmarks/paper/goal_classifier.py " + " ".join(sys.argv[1:])}
    if not args.skip_mpc:
        settings = replace(QUICK, plans=mode["plans"], compile=args.compile)
        cache_path = Path("runs/cache") / args.out.with_suffix(".jobs.jsonl").name
        cache = {}
        if cache_path.is_file():
            for line in cache_path.read_text().splitlines():
                try:
                    row = json.loads(line)
                    cache[row["key"]] = row["result"]
                except (json.JSONDecodeError, KeyError):
                    pass  # a torn last line
        from vismpc.checkpoint import weights_digest

        digest = (weights_digest(classifier) or "none")[:12]  # episodes of another classifier are not reused
        compiled = "/compiled" if args.compile else ""  # eager and compiled episodes are kept apart
        key = lambda job: f"{args.mode}/{job[0]}/{job[1]}/{job[2]}/seed{job[3]}/clf{digest}{compiled}"
        # task-major order, so a stopped run has finished the same tasks in every setting and row
        jobs = [(s, m, i, args.seed) for i in range(n_tasks) for s in SETTINGS for m in rows_run]
        todo = [] if args.partial else [j for j in jobs if key(j) not in cache]
        make = lambda: GoalTaskRunner(str(eval_path), args.sna, str(classifier), settings)
        it = parallel_imap(make, todo, args.workers, progress="goal-classifier episodes")
        try:
            for job, result in zip(todo, it, strict=True):
                cache[key(job)] = result
                with cache_path.open("a") as f:
                    f.write(json.dumps({"key": key(job), "result": result}) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
        finally:
            it.close()
        if args.partial:  # the first tasks that every setting and row has finished
            n_tasks = next((i for i in range(n_tasks) if any(key((s, m, i, args.seed)) not in cache
                                                             for s in SETTINGS for m in rows_run)), n_tasks)
            report["partial"] = f"{n_tasks} of {args.tasks or mode['tasks']} tasks"
            if n_tasks == 0:
                raise SystemExit("--partial: no task has finished in every setting and row yet")
        for s in SETTINGS:
            report["mpc"][s] = {}
            for m in rows_run:
                rows = [cache[key((s, m, i, args.seed))] for i in range(n_tasks)]
                report["mpc"][s][m] = {"success": float(np.mean([r["success"] for r in rows])), "tasks": len(rows),
                                       "scorer_said_done": float(np.mean([r["scorer_done_at"][-1] is not None
                                                                          for r in rows])),
                                       **diagnosis(rows)}
        report["tasks"] = [vars(mpc_task(i, "sequential", len(evaluation.pair_list))) for i in range(n_tasks)]
        report["claims"] = []
        for v in ["", *(f"/{v}" for v in variants)]:
            beats = all(report["mpc"][s][f"caml{v}"]["success"]
                        > max(report["mpc"][s][f"{m}{v}"]["success"] for m in METHODS[1:]) for s in SETTINGS)
            report["claims"].append({"text": "the meta-learned classifier beats both baselines in every setting"
                                     + (f" (planner {v[1:]}, ours)" if v else " (the paper's CEM)"),
                                     "holds": bool(beats)})
    report["wall_s"] = round(time.time() - start, 1)
    write_report(args.out, stamp(report), markdown(report))
    draw_goal_images(evaluation, ROOT / "docs" / "goal_classifier.png")
    if not args.skip_mpc and not args.partial:  # the README's GIF: sequential task 0 with the meta-learned classifier
        gif = ROOT / "docs" / "goal_classifier_run.gif"
        row = GoalTaskRunner(str(eval_path), args.sna, str(classifier), settings).run(
            ("sequential", "caml", 0, args.seed), out_gif=gif)
        print(f"wrote {gif} ({row['relations']}: success {row['success']})")


def cached_accuracy(path: Path, evaluation: GoalExamples, eval_path: Path, classifier: Path, seed: int) -> dict:
    """`few_shot_accuracy`, reused from `path` when it was computed for the same classifier weights,
    goal-example file and seed (it takes ~13 min here: the from-scratch baseline trains per task)."""
    import hashlib

    from vismpc.checkpoint import weights_digest

    key = {"classifier": weights_digest(classifier), "seed": seed,
           "examples": hashlib.sha256(eval_path.read_bytes()).hexdigest()[:16]}
    if path.is_file():
        cached = json.loads(path.read_text())
        if cached.get("key") == key:
            return cached["accuracy"]
    accuracy = few_shot_accuracy(evaluation, classifier, seed=seed)
    path.write_text(json.dumps({"key": key, "accuracy": accuracy}, indent=1) + "\n")
    return accuracy


def diagnosis(rows: list[dict]) -> dict:
    """Why episodes failed, over those that recorded it (episodes cached before the fields existed
    lack them): the last relation's bearing offset (degrees; 35 or less is needed) at the start,
    the best during the episode and the end, and how far object a (the one to place) moved (cm)."""
    rows = [r for r in rows if "offset_deg" in r]
    if not rows:
        return {}
    offsets = np.array([r["offset_deg"][-1] for r in rows])  # [n,3]
    return {"diagnosed": len(rows), "offset_deg_start_best_end": offsets.mean(0).round(1).tolist(),
            "object_a_moved_cm": round(float(np.mean([r["moved_cm"][0] for r in rows])), 2)}


def markdown(report: dict) -> str:
    acc = report["few_shot_accuracy"]
    lines = [f"# Few-shot goal classifier (VF §5.4, §8.3), {report['mode']} mode", "",
             f"K = {report['k']} positives per task; {acc['tasks']} held-out tasks of novel objects "
             "(shape and colour held out); query: 10 positives + 10 negatives each."
             + (f" MPC: {len(report['tasks'])} tasks per setting, success from the simulator's poses."
                if report["mpc"] else "")
             + (f" **Partial run: {report['partial']}.**" if "partial" in report else ""), "",
             "| method | few-shot accuracy |" + "".join(f" MPC success, {s} |" for s in report["mpc"]),
             "| --- | --- |" + "".join(" --- |" for _ in report["mpc"])]
    names = list(next(iter(report["mpc"].values()))) if report["mpc"] else list(METHODS)
    for m in names:
        cells = "".join(f" {report['mpc'][s][m]['success']:.2f} |" for s in report["mpc"])
        lines.append(f"| {m} | {acc[m.partition('/')[0]]:.3f} |" + cells)
    rows = [(s, m, report["mpc"][s][m]) for s in report["mpc"] for m in names if "diagnosed" in report["mpc"][s][m]]
    if rows:
        lines += ["", "Why episodes fail (the last relation of each task; a positive label needs a bearing offset of "
                  "35 degrees or less): mean offset at the start, the best reached and the end, how far the object "
                  "to place moved, and how often the scorer said done.", "",
                  "| setting | method | episodes | offset start / best / end (deg) | object moved (cm) | "
                  "scorer said done (all) | success (all) |", "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {s} | {m} | {r['diagnosed']} | " + " / ".join(f"{v:.0f}" for v in r["offset_deg_start_best_end"])
                  + f" | {r['object_a_moved_cm']:.1f} | {r['scorer_said_done']:.2f} | {r['success']:.2f} |"
                  for s, m, r in rows]
    lines += ["", "Per relation (few-shot accuracy): " + "; ".join(
        f"{r}: " + ", ".join(f"{m} {v:.2f}" for m, v in row.items()) for r, row in acc["per_relation"].items())]
    for claim in report.get("claims", [report["claim"]] if "claim" in report else []):
        lines += ["", f"Claim ({claim['text']}): **{'holds' if claim['holds'] else 'fails'}**."]
    lines += ["", f"Wall time {report['wall_s']} s on {report['machine']} (few-shot accuracy cached between runs); "
              f"rerun with `{report['command']}`."]
    return "\n".join(lines) + "\n"


def draw_goal_images(examples: GoalExamples, path: Path, k: int = 5) -> None:
    """The K goal images of the first held-out task of each directional relation, one row each."""
    import imageio.v3 as iio

    from vismpc.viz import upscale

    rows = []
    for r in range(4):
        pos, _ = examples.task_indices(0, r)
        if len(pos) >= k:
            rows.append(np.concatenate(list(examples.images[pos[:k]]), 1))
    if rows:
        path.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(path, upscale(np.concatenate(rows, 0), 2))
        print(f"wrote {path} (rows: {', '.join(RELATIONS[:len(rows)])} of held-out pair 0)")


if __name__ == "__main__":
    main()
