"""The dynamics model's fit on MPE's contacts (docs/algorithms/vip.md): DynamicsModel trained on
24000 transitions of a run's policy plus N(0, 0.2^2) exploration, the velocity rate's median
relative error at contact-free and in-contact states.

    python benchmarks/probes/vip_model_fit.py RUN.pt [free] [huber DELTA]

free: train on contact-free transitions only; huber DELTA: the Huber loss at DELTA standard
deviations instead of the square.
"""
import sys

import numpy as np
import torch

torch.set_num_threads(1)
from hjbcheck import tasks
from hjbcheck.algorithms.networks import DynamicsModel
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.training.runfile import load_run

run = load_run(sys.argv[1]); task = run.task; pol = policy_of(run.algo)
env = tasks.environment(task, 0); env.seed(5)
rng = np.random.default_rng(5)
X, U, DT, XN = [], [], [], []
x = env.reset(8)
for k in range(3000):
    dt = env.draw_dt(8)
    u = env.clip_action(pol(x, dt) + 0.2 * rng.standard_normal((8, 6)))
    s = env.step(u, dt); X.append(x); U.append(u); DT.append(s.dt); XN.append(s.x_next)
    x = env.reset(8) if (k + 1) % task.episode_steps == 0 else s.x_next
X, U, DT, XN = map(np.concatenate, (X, U, DT, XN))
T = lambda a: torch.as_tensor(a, dtype=torch.float32)
g = torch.Generator().manual_seed(0)
m = DynamicsModel(18, 6, (128, 128), "silu", g)
idx0 = np.arange(256)
m.fit_normalisation(T(X[idx0]), T(U[idx0]), T(DT[idx0]), T(XN[idx0]))
opt = torch.optim.Adam(m.parameters(), lr=1e-3)
test = np.random.default_rng(1).integers(0, len(X), 2000)
vel = [2, 3, 6, 7, 10, 11]
p, v, mk = task.split(X[test]); d = task.pair_distances(p); free = d.min(axis=1) > 0.3
def err():
    with torch.no_grad():
        h = m.rate(T(X[test]), T(U[test]), T(DT[test])).numpy()
    tgt = (XN[test] - X[test]) / DT[test][:, None]
    e = np.linalg.norm((h - tgt)[:, vel], axis=1) / np.linalg.norm(tgt[:, vel], axis=1)
    return np.median(e[free]), np.median(e[~free]), np.mean(e[free])
gen = np.random.default_rng(2)
pp, _, _ = task.split(X); pn, _, _ = task.split(XN); keep = np.flatnonzero((task.pair_distances(pp).min(axis=1) > 0.32) & (task.pair_distances(pn).min(axis=1) > 0.32)) if "free" in sys.argv else np.arange(len(X))
for i in range(1, 3001):
    b = keep[gen.integers(0, len(keep), 256)]
    if "huber" in sys.argv:
        tgt = m.rate_norm((T(XN[b]) - T(X[b])) / T(DT[b])[:, None])
        pred = m.net(m.input_norm(torch.cat([T(X[b]), T(U[b]), T(DT[b])[:, None]], dim=1)))
        loss = torch.nn.functional.huber_loss(pred, tgt, delta=float(sys.argv[-1]), reduction="sum") / len(b)
    else:
        loss = m.loss(T(X[b]), T(U[b]), T(DT[b]), T(XN[b]))
    opt.zero_grad(); loss.backward(); opt.step()
    if i in (500, 1000, 3000):
        print(i, loss.item(), "median rel err velocity rate (free, contact, mean free)", err(), flush=True)
print("std of rate targets", ((XN - X) / DT[:, None]).std(axis=0)[vel], "input std", m.input_norm.std.numpy())
