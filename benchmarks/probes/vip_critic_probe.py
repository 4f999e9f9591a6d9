"""Critic-only probe on mpe-spread (docs/algorithms/vip.md, "Why the critic's velocity gradient
is wrong"): VIP's critic and models trained on transitions of a FIXED policy (the
fixed-assignment PD law, or a run's actors with fixed=RUN.pt) plus Gaussian exploration, the
policy held as VIP's mean policy in the residual and VGI; V against the task-law Monte-Carlo
value (32 states, 64 rollouts) and grad V against the pathwise gradient (16 states, 8
rollouts) of that policy, and the learned velocity rate against the simulator's.

    python benchmarks/probes/vip_critic_probe.py NAME UPDATES [key=value ...]

key=value: any VIPConfig field (JSON values), task.<param>, behaviour_std, transitions, seed,
fixed (a run file), pretrain (model steps before the critic's). Writes OUT/NAME.json and caches
the references in OUT (OUT: $PROBE_OUT or runs/probes).
"""
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

torch.set_num_threads(1)


from probe_cache import dump, load, reference_path, run_tag

from hjbcheck import tasks
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.algorithms.vip import VIP
from hjbcheck.algorithms.vip.config import VIPConfig
from hjbcheck.audit.environment.monte_carlo import (
    compare_value,
    coordinate_groups,
    monte_carlo_value,
    sample_states,
)
from hjbcheck.audit.environment.pathwise import (
    compare_pathwise,
    pathwise_gradient,
    policy_jacobian_of,
)
from hjbcheck.tasks.scripted import SPREAD_GAINS

name, updates = sys.argv[1], int(sys.argv[2])
over = {}
for kv in sys.argv[3:]:
    k, v = kv.split("=", 1)
    over[k] = json.loads(v)
task_params = {k[5:]: over.pop(k) for k in list(over) if k.startswith("task.")}
noise = over.pop("behaviour_std", 0.3)
transitions = over.pop("transitions", 24000)
seed = over.pop("seed", 111)
task = tasks.make("mpe-spread", **task_params)
kp, kd = SPREAD_GAINS
c = task.controlled

def pd_torch(x, dt):
    p, v, marks = task.split(x)
    u = kp * (marks[:, :c] - p[:, :c]) - kd * v[:, :c]
    return torch.clamp(u.reshape(x.shape[0], -1), -1.0, 1.0)

# the project's numpy policy and its Jacobian (zero rows where the clip binds) of the torch law
pd_np = policy_of(SimpleNamespace(policy=pd_torch, device="cpu"))
pd_jac = policy_jacobian_of(SimpleNamespace(policy=pd_torch, device="cpu"), np.ones(task.action_dim))

fixed = over.pop("fixed", "pd")
pretrain = over.pop("pretrain", 0)
if fixed != "pd":  # a trained run's deterministic policy, held fixed
    from hjbcheck.training.runfile import load_run
    run = load_run(fixed)
    task = run.task
    src = run.algo
    pd_torch = lambda x, dt: src._mean_action(x, dt)
    pd_np = policy_of(src)
    pd_jac = policy_jacobian_of(src, task.u_max)
tag = ("_".join(f"{k}={v}" for k, v in sorted(task_params.items())) or "default"
       if fixed == "pd" else run_tag(fixed))
ref_path = reference_path(tag)
env = tasks.environment(task, 0)
if Path(ref_path).exists():
    states, mc, pw = load(ref_path)
else:
    t0 = time.time()
    states = sample_states(env, pd_np, 32, seed=0)
    mc = monte_carlo_value(env, pd_np, states, repeats=64, seed=1)
    pw = pathwise_gradient(env, pd_np, pd_jac, states[:16], repeats=8, seed=2,
                           tail_tolerance=1e-2)
    dump((states, mc, pw), ref_path)
    print(f"references in {time.time() - t0:.0f}s", flush=True)

# data: the fixed policy plus Gaussian noise, the task's dt law and episodes, 8 copies
rng = np.random.default_rng(seed)
env.seed(seed)
copies = 8
x = env.reset(copies)
buf = {k: [] for k in ("x", "u", "r", "R", "x_next", "dt", "terminal")}
k = 0
while len(buf["x"]) * copies < transitions:
    dt = env.draw_dt(copies)
    u = env.clip_action(pd_np(x, dt) + noise * rng.standard_normal((copies, task.action_dim)))
    s = env.step(u, dt)
    for key, val in (("x", x), ("u", u), ("r", s.reward_rate), ("R", s.discounted_reward),
                     ("x_next", s.x_next), ("dt", s.dt), ("terminal", s.terminal.astype(float))):
        buf[key].append(np.array(val, dtype=float))
    k += 1
    x = env.reset(copies) if k % task.episode_steps == 0 else s.x_next
data = {key: np.concatenate(v) for key, v in buf.items()}
N = len(data["x"])

cfg = VIPConfig(**{"actor_delay_steps": 10**9, **over})
algo = VIP(task, cfg, seed=seed)
algo._mean_action = pd_torch
groups = coordinate_groups(task)

def evaluate():
    xt = algo._tensor(states)
    v = algo.value(xt).detach().double().numpy()
    g = algo.value_grad(torch.as_tensor(pw.states)).detach().double().numpy()
    cv = compare_value(mc, v)
    cg = compare_pathwise(pw, g, groups)
    keep = ~pw.terminated
    per = np.linalg.norm(g - pw.grad, axis=1)[keep] / np.linalg.norm(pw.grad, axis=1)[keep]
    vel = groups["velocities"]
    pv = (np.linalg.norm((g - pw.grad)[:, vel], axis=1) / np.linalg.norm(pw.grad[:, vel], axis=1))[keep]
    # the learned rate at dt 0 against the simulator's drift, velocity rows, per state
    uu = pd_np(states, np.full(len(states), 0.1))
    p, vv, marks = task.split(states)
    _, acc = task._rates(p, vv, marks, task._force(uu))
    fh = algo.dynamics.rate(algo._tensor(states), algo._tensor(uu), algo._tensor(np.zeros(len(states)))).detach().numpy()
    _, v2, _ = task.split(fh)
    ferr = np.linalg.norm((v2 - acc).reshape(len(states), -1), axis=1) / np.linalg.norm(acc.reshape(len(states), -1), axis=1)
    return {"V": cv["rel_l2"], "V_const": cv["constant_critic"]["rel_l2"], "fv_med": float(np.median(ferr)),
            "g_med": float(np.median(per)), "gv_med": float(np.median(pv)),
            **{f"g_{k}": cg[k]["rel_l2"] for k in cg if isinstance(cg[k], dict)},
            **{f"cos_{k}": cg[k]["cosine_mean"] for k in cg if isinstance(cg[k], dict)}}

gen = np.random.default_rng(seed + 1)
t0 = time.time()
for i in range(pretrain):
    idx = gen.integers(0, N, 256)
    b = {k: algo._tensor(v[idx]) for k, v in data.items()}
    out = algo.update_models(b)
    if (i + 1) % max(1, pretrain // 5) == 0:
        print("pretrain", i + 1, out, flush=True)
rows = []
for i in range(1, updates + 1):
    idx = gen.integers(0, N, 256)
    out = algo.update({k: v[idx] for k, v in data.items()}, step=i)
    if i % max(1, updates // 6) == 0 or i == updates:
        e = evaluate()
        e.update(step=i, res=out.get("critic_res"), vgi=out.get("critic_vgi"),
                 dyn=out.get("model_dynamics"), rew=out.get("model_reward"), t=time.time() - t0)
        rows.append(e)
        print(name, json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in e.items()}), flush=True)
print("REF", "||V||", float(np.linalg.norm(mc.value)), "unc", float(np.linalg.norm(mc.uncertainty) / np.linalg.norm(mc.value)),
      "pw unc", float(np.linalg.norm(pw.uncertainty) / np.linalg.norm(pw.grad)), "terminated", int(pw.terminated.sum()))
Path(ref_path).with_name(f"{name}.json").write_text(json.dumps(rows))
