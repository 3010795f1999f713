import subprocess
import sys

import numpy as np


def test_envs_import_nothing_from_data():
    code = ("import sys, vismpc.envs, vismpc.envs.tasks, vismpc.envs.policy; "
            "bad = sorted(m for m in sys.modules if m.startswith('vismpc.data')); assert not bad, bad")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_collect_keeps_the_old_policy_names():
    import vismpc.data.collect as collect
    import vismpc.envs.policy as policy

    assert collect.RandomPushPolicy is policy.RandomPushPolicy
    assert collect.RandomPushConfig is policy.RandomPushConfig


def test_collected_actions_are_the_policy_driven_with_the_episode_seed():
    from vismpc.data.collect import collect_episode
    from vismpc.envs import RandomPushConfig, RandomPushPolicy, make_env

    env = make_env("top-down", height=16, width=16, depth=False)
    ep = collect_episode(env, seed=4, length=12)
    env.reset(seed=4)
    pol = RandomPushPolicy(RandomPushConfig(), np.random.default_rng(4))
    actions = []
    for _ in range(11):
        actions.append(pol.act(env))
        env.step(actions[-1])
    assert np.array_equal(ep["action"][:-1], np.stack(actions)) and not ep["action"][-1].any()
