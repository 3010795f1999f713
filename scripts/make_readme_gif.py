"""Regenerates docs/variants.gif: one random-policy episode of each env variant, both cameras.

Run: .venv/bin/python scripts/make_readme_gif.py
"""

import numpy as np

from vismpc.data.collect import collect_episode
from vismpc.envs import make_env
from vismpc.viz import upscale, write_gif

rows = []
for variant in ("top-down", "angled", "occlusions", "multi-object"):
    env = make_env(variant, height=96, width=96, depth=False)
    ep = collect_episode(env, seed=3, length=40)
    rows.append(np.concatenate([ep[f"rgb/{c}"] for c in env.camera_names], axis=2))
    env.close()
frames = upscale(np.concatenate([np.concatenate(rows[:2], axis=2), np.concatenate(rows[2:], axis=2)], axis=1), 2)
print(write_gif("docs/variants.gif", frames))
