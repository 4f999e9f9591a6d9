"""Supervised upper bound for vip_critic_probe.py: the critic's network (128x128 tanh) fitted by
regression to Monte-Carlo values of a run's policy at 4000 states of its own episodes (4
rollouts each at the task's law; 3200 train, 800 test), judged on the probe's reference states.

    python benchmarks/probes/vip_value_regression.py RUN.pt [raw|centred|relative]

The second argument is the input: the raw state, positions relative to the landmarks'
centroid, or every agent-landmark and agent-agent offset plus the velocities. Needs the probe's
reference file for that run in $PROBE_OUT (default runs/probes).
"""
import time

import numpy as np
import torch

torch.set_num_threads(1)


import os
import sys

from probe_cache import dump, load, reference_path, run_tag, trusted

from hjbcheck import tasks
from hjbcheck.algorithms.networks import ValueNetwork
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit.environment.monte_carlo import (
    coordinate_groups,
    monte_carlo_value,
    sample_states,
)
from hjbcheck.training.runfile import load_run

RUN = sys.argv[1]
run = load_run(RUN); t = run.task; pol = policy_of(run.algo)
env = tasks.environment(t, 0)
states, mc, pw = load(reference_path(run_tag(RUN)))
t0 = time.time()
targets_path = reference_path(run_tag(RUN), "regression")
if os.path.exists(targets_path):
    X, Y = load(targets_path)
else:
    X = sample_states(env, pol, 4000, seed=77)
    Y = monte_carlo_value(env, pol, X, repeats=4, seed=78).value
    dump((X, Y), targets_path)
print("targets", time.time() - t0, flush=True)
mode = sys.argv[2] if len(sys.argv) > 2 else "raw"
n_b, n_l = t.n_bodies, t.n_landmarks
# a fixed linear map of the state: raw; positions relative to the landmarks' centroid; or
# every agent-landmark and agent-agent offset plus the velocities (translation-invariant)
rows = []
def e(k):
    v = np.zeros(18); v[k] = 1; return v
P = lambda i, d: 4 * i + d
L = lambda j, d: 4 * n_b + 2 * j + d
if mode == "raw":
    W = np.eye(18)
elif mode == "centred":
    for k in range(18):
        v = e(k)
        if k not in [P(i, 2 + d) for i in range(n_b) for d in range(2)]:  # a position
            d = (k - 4 * n_b) % 2 if k >= 4 * n_b else k % 4
            v = v - sum(e(L(j, d)) for j in range(n_l)) / n_l
        rows.append(v)
    W = np.array(rows)
else:
    for i in range(n_b):
        for d in range(2):
            rows.append(e(P(i, 2 + d)))
            for j in range(n_l):
                rows.append(e(L(j, d)) - e(P(i, d)))
            for k in range(i + 1, n_b):
                rows.append(e(P(k, d)) - e(P(i, d)))
    W = np.array(rows)
Wt = torch.as_tensor(W, dtype=torch.float32)
print(mode, W.shape, flush=True)
g = torch.Generator().manual_seed(0)
inner = ValueNetwork(W.shape[0], (128, 128), "tanh", g)
net = lambda x: inner(x @ Wt.T)
opt = torch.optim.Adam(inner.parameters(), lr=1e-3)
Xt, Yt = torch.as_tensor(X, dtype=torch.float32), torch.as_tensor(Y, dtype=torch.float32)
groups = coordinate_groups(t)
rng = np.random.default_rng(0)
for i in range(1, 20001):
    b = rng.integers(0, 3200, 256)
    loss = ((net(Xt[b]) - Yt[b]) ** 2).mean()
    opt.zero_grad(); loss.backward(); opt.step()
    if i in (1000, 3000, 10000, 20000):
        with torch.no_grad():
            test = ((net(Xt[3200:]) - Yt[3200:]).norm() / Yt[3200:].norm()).item()
            v = net(torch.as_tensor(states, dtype=torch.float32)).double().numpy()
        xs = torch.as_tensor(pw.states, dtype=torch.float32).requires_grad_(True)
        gr = torch.autograd.grad(net(xs).sum(), xs)[0].double().numpy()
        keep = trusted(pw)
        per = np.linalg.norm(gr - pw.grad, axis=1)[keep] / np.linalg.norm(pw.grad, axis=1)[keep]
        vel = groups["velocities"]
        cos = lambda a, b: np.mean(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1))
        print(i, "train", loss.item() ** 0.5, "test rel", test, "V rel at ref states", np.linalg.norm(v - mc.value) / np.linalg.norm(mc.value),
              "g_med", np.median(per), "cos pos", cos(gr[keep][:, groups["positions"]], pw.grad[keep][:, groups["positions"]]),
              "cos vel", cos(gr[keep][:, vel], pw.grad[keep][:, vel]), flush=True)
