import json, sys
from dataclasses import replace
import torch
torch.set_num_threads(1)
import numpy as np
new = "vismpc.mpc" in sys.argv[1:]
if new:
    from vismpc.mpc import QUICK, load_world, run_pixel_task as run_task
    from vismpc.envs.visual_tasks import make_benchmark_env, sample_pushing_task
else:
    from vismpc.evaluate.video_push import QUICK, load_world, run_task, make_benchmark_env, sample_pushing_task
out = {}
env = make_benchmark_env()
for planner in ["cem", "random"]:
    name = planner if not new or planner == "cem" else "uniform"
    s = replace(QUICK, plans=3, precision="fp32", planner=name)
    world = load_world("assets/demo/sna-angled", s, "cpu")
    task = sample_pushing_task(env, 10_003)
    r = run_task(env, task, world, s)
    out[planner] = [r.start_dist_px, r.final_dist_px, r.tracking_error_px, r.belief_px]
if new:
    from vismpc.api import plan_keypoint_task
else:
    from vismpc.api import plan_keypoint_task
r = plan_keypoint_task("assets/demo/top-down-sds", "/tmp/kp_equiv.gif", seed=2, steps=4)
out["keypoints"] = [r["initial_error"], r["final_error"]]
print(json.dumps(out))
