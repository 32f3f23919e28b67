import sys
import time
from functools import partial

import torch
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from semi_torchrl.utils.threads import keep_torch_threads
from semi_torchrl.data.collection import _episode_frames, _local_collector, make_collect_env
from semi_torchrl.evaluation.rollout import eval_transforms, prepare_policy
from semi_torchrl.trainers import load_policy, load_vqvae


def sub(towns, seed, start, stride):
    return make_collect_env(
        towns, seed=seed, start=start, stride=stride, single_thread=True, max_steps=250, bev_size=64
    )


def env_fn(vq, W, B, w):
    if B == 1:
        env = TransformedEnv(sub(["central"], 1001, w, W))
    else:
        env = TransformedEnv(
            SerialEnv(B, [partial(sub, ["central"], 1001, w + b * W, W * B) for b in range(B)])
        )
    for t in eval_transforms("semi", vq, 4):
        env.append_transform(t)
    return env


if __name__ == "__main__":
    B = int(sys.argv[1])
    W = 2
    frames = int(sys.argv[2])
    vq = load_vqvae("/tmp/s15/mj/run/vqvae/vqvae.pt")
    pol = load_policy("/tmp/s15/mj/run/dagger2/policy/policy_semi.pt", "semi")
    with keep_torch_threads():
        probe = env_fn(vq, 1, 1, 0)
        actor = prepare_policy(pol, "semi", probe)
        probe.close()
    fns = [partial(env_fn, vq, W, B, w) for w in range(W)]
    t0 = time.time()
    n = 0
    eps = {}
    with (
        _local_collector(fns, actor, 251 * B) as c,
        torch.no_grad(),
        set_exploration_type(ExplorationType.DETERMINISTIC),
    ):
        for td in c:
            if n == 0:
                t1 = time.time()
            f = _episode_frames(td)
            eps[int(f["episode"][0])] = f
            n += f.shape[0]
            if n >= frames:
                break
    t2 = time.time()
    print(
        f"B={B} frames={n} eps={len(eps)} wall={t2 - t0:.1f} first={t1 - t0:.1f} rate_after_first={(n) / (t2 - t1):.1f} rate_wall={n / (t2 - t0):.1f}"
    )
    torch.save({k: (v["action"], v["speed"]) for k, v in eps.items()}, f"/tmp/s16/dagb_B{B}.pt")
