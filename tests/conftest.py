import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import torch  # noqa: E402

# pytest runs with 2 workers on 2 cores (`make test`): one intra-op thread each avoids oversubscription
torch.set_num_threads(1)
