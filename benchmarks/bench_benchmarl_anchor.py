"""Benchmark: BenchMARL's MAPPO on the oscillator against hjbcheck's MAPPO (an external anchor).

BenchMARL (github.com/facebookresearch/BenchMARL) is trained on hjbcheck's oscillator behind a
TorchRL environment (`OscillatorEnv`), and hjbcheck's `--algo mappo` on the same task, at the
same fixed decision interval, discount, episode length, budget and seeds; both trained policies
then go through the same audit (hjbcheck.audit_critic, the call behind `hjbcheck audit`, default
settings: 512 "trajectory" states, seed 0), which reports for each

- the policy's relative L2 error against the optimal law u* (LQR where the bound is inactive,
  trajectory optimisation where it is not), and the critic's value and gradient errors;
- the mean discounted return from the audit's initial states under the task's random dt, and
  at the fixed training dt 0.05, against the LQR law u = clip(-Kx) on the same initial states
  and dt draws, as the gap (J_LQR - J) / |J_LQR|; the zero action's gap beside them (the
  trivial baseline).

The environment (what BenchMARL sees):

- the state steps by hjbcheck's Simulator (exact zero-order-hold integration, the training
  loop's "auto" integrator) at the fixed dt `train_dt` of MAPPOConfig (0.05), from the task's
  initial distribution (seeded by the experiment's seed);
- one agent group "agents", agent i's action the task's block task.agent_actions[i] in
  [-u_max, u_max]; each agent observes the whole state x (hjbcheck's MAPPO's default
  observation "full", the same coordinates in the same order), and BenchMARL's centralised
  critic the state x ("state");
- the reward of a step, to every agent, is hjbcheck's R = integral_0^dt e^{-rho s} r ds (the
  discounted reward integral over the step that hjbcheck's MAPPO trains on), with the per-step
  discount gamma = e^{-rho dt} (0.9536 at rho 0.95), so the discounted return sum_k gamma^k R_k
  is the continuous-time discounted return hjbcheck audits;
- an episode is task.episode_steps steps (50), a time limit (truncated, not terminated, so
  GAE bootstraps there as hjbcheck's does).

BenchMARL runs with its own defaults (conf/algorithm/mappo.yaml, conf/experiment/
base_experiment.yaml, conf/model/layers/mlp.yaml for actor and critic) except: the budget
(max_n_frames = hjbcheck's environment steps x train.n_envs transitions, which BenchMARL rounds
up to whole batches of on_policy_collected_frames_per_batch), gamma (above), the loggers (csv
only: wandb is not installed), render off (the environment has no renderer), and
share_policy_params false: with every agent observing the same x a shared network gives every
agent the same action at every state (u1(x) = u2(x)), which the LQR law is not (it is close to
it only near x1 = x2, where the oscillator's episodes start), while one network per agent is
hjbcheck's MAPPO's (`--share-policy-params` runs BenchMARL's default). The settings that
differ between the two MAPPOs are listed in the results file (`DIFFERENCES`).

Two Python environments: BenchMARL 1.5 needs torchrl < 0.12 and hjbcheck's baselines extra
torchrl 0.15 (constraints.txt), so this script runs in the project's environment (hjbcheck's
MAPPO, the audits of its runs) and starts itself with `--worker` in a separate one that has
BenchMARL (training BenchMARL and auditing its policy with the same hjbcheck code). Without
one (`--benchmarl-python`, or $HJBCHECK_BENCHMARL_PYTHON, missing or unable to import
benchmarl) it prints why and exits 0 (the default CI does not install BenchMARL). The separate
environment:

    python3 -m venv /path/venv-benchmarl
    /path/venv-benchmarl/bin/pip install torch==2.13.0
    /path/venv-benchmarl/bin/pip install -c <(grep '^torch==' constraints.txt) benchmarl==1.5.2
    /path/venv-benchmarl/bin/pip install -c <(grep '^torch==' constraints.txt) -e .

Writes the section "BenchMARL's MAPPO against hjbcheck's"
(benchmarks/results/benchmarl-s-mappo-against-hjbcheck-s.md; with --share-policy-params
"BenchMARL's MAPPO with a shared actor against hjbcheck's"):

    .venv/bin/python benchmarks/bench_benchmarl_anchor.py --benchmarl-python PY \
        [--seeds 111,112,113] [--steps 5000] [--out-dir runs/bench_benchmarl] \
        [--share-policy-params] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from results import code_version, command_line, publish

from analytic import lqr
from hjbcheck import audit_critic, tasks
from hjbcheck.algorithms.baselines.torchrl_mappo import MAPPOConfig
from hjbcheck.support.files import write_text
from hjbcheck.tasks.rollout import zero_policy
from hjbcheck.training.config import TrainConfig
from hjbcheck.training.loop import DEFAULT_STEPS

SECTION = "BenchMARL's MAPPO against hjbcheck's"
# --share-policy-params (BenchMARL's default experiment setting) writes its own file.
SECTION_SHARED = "BenchMARL's MAPPO with a shared actor against hjbcheck's"
TASK = "oscillator"
DEFAULT_SEEDS = (111, 112, 113)
ENV_PYTHON = "HJBCHECK_BENCHMARL_PYTHON"
METRICS = (  # key, column heading
    ("policy", "policy rel L2"),
    ("return_gap_lqr", "return gap vs LQR (random dt)"),
    ("return_gap_lqr_fixed", "return gap vs LQR (dt 0.05)"),
    ("value", "value rel L2"),
    ("gradient", "grad V rel L2"),
    ("train_s", "training time (s)"),
)
# (setting, hjbcheck's MAPPO, BenchMARL's MAPPO default) for the settings that differ; each
# from MAPPOConfig / TrainConfig and BenchMARL 1.5's conf/algorithm/mappo.yaml,
# conf/experiment/base_experiment.yaml and conf/model/layers/mlp.yaml.
DIFFERENCES = (
    ("policy distribution",
     "Gaussian N(mu, sigma^2) on a = u/u_max, mu = tanh(net), the action clipped",
     "TanhNormal on [-u_max, u_max] (use_tanh_normal)"),
    ("policy std",
     ("the shared exploration schedule: 0.3 u_max for 1000 steps, then decaying to 0.05 "
     "(std 'schedule')"),
     "state-dependent, the network's second output through biased_softplus_1.0"),
    ("actor network", "one per agent, FC 128-128-64 ReLU",
     "FC 256-256 Tanh (mlp.yaml), shared by the agents (share_policy_params, unless false)"),
    ("critic network", "V(x), FC 128-128 tanh",
     "V(state), FC 256-256 Tanh, shared (share_param_critic)"),
    ("optimiser", "Adam, lr 3e-4 actors, 1e-3 critic, eps 1e-8",
     "Adam, lr 5e-5 for both, eps 1e-6"),
    ("gradient clipping", "none", "gradient norm clipped at 5"),
    ("GAE lambda", "0.95", "0.9"),
    ("rollout per update", "400 transitions (8 parallel episodes x 50 steps)",
     "6000 frames (10 parallel environments x 600 steps)"),
    ("gradient steps per update", "10 epochs x 4 minibatches of 100",
     "45 minibatches of 400 (3 passes over the rollout)"),
    ("advantage normalisation", "over the rollout", "none (normalize_advantage false)"),
    ("critic loss",
     "squared error, summed with the actor loss, separate optimisers",
     "l2, critic_coef 1, its own optimiser"),
    ("entropy bonus", "0", "0"),
    ("clip epsilon", "0.2", "0.2"),
)


# --------------------------------------------------------------------------------------------
# The audit both policies go through
# --------------------------------------------------------------------------------------------

def audit_numbers(task, critic, policy, cache_dir: Path, source: str) -> dict:
    """hjbcheck's audit of a critic and its policy on `task`, with the LQR law and the zero
    action compared on the same rollouts: errors, returns and return gaps (module docstring)."""
    solution = lqr.solve_problem(task)

    def lqr_law(x, dt):
        return task.clip_action(solution.control(x))

    audit = audit_critic(critic, task, policy=policy, cache_dir=cache_dir,
                         compare={"lqr": lqr_law, "zero": zero_policy(task.action_dim)},
                         source=source).to_dict()
    sweep = audit["dt_sweep"]
    at = sweep["dt_grid"].index(MAPPOConfig().train_dt)

    def gap(own, reference):
        return (reference - own) / abs(reference) if own is not None else math.inf

    curves = sweep["policies"]
    lqr_random, lqr_fixed = (curves["lqr"]["random_dt"]["mean_return"],
                             curves["lqr"]["mean_return"][at])
    own_random, own_fixed = audit["policy"]["return"], curves["audited"]["mean_return"][at]
    zero_random, zero_fixed = (curves["zero"]["random_dt"]["mean_return"],
                               curves["zero"]["mean_return"][at])
    return {
        "value": audit["value"]["rel_l2"],
        "gradient": audit["gradient"]["rel_l2"],
        "policy": audit["policy"]["rel_l2"],
        "return": own_random, "return_fixed": own_fixed,
        "lqr_return": lqr_random, "lqr_return_fixed": lqr_fixed,
        "return_gap_lqr": gap(own_random, lqr_random),
        "return_gap_lqr_fixed": gap(own_fixed, lqr_fixed),
        "zero_gap_lqr": gap(zero_random, lqr_random),
        "zero_gap_lqr_fixed": gap(zero_fixed, lqr_fixed),
        "states": audit["ground_truth"]["n_states"],
        "rollouts": audit["policy"]["return_how"]["count"],
    }


# --------------------------------------------------------------------------------------------
# hjbcheck's MAPPO (the project's environment)
# --------------------------------------------------------------------------------------------

def hjbcheck_mappo(seed: int, steps: int, out_dir: Path) -> dict:
    """Train (or reuse) a default `hjbcheck train oscillator --algo mappo` run and audit it."""
    from bench_vip_seeds import run_path, train_one

    from hjbcheck.training.runfile import load_run

    path = run_path(out_dir, "mappo", seed)
    trained = train_one("mappo", seed, steps, str(path), 1)
    run = load_run(path)
    row = audit_numbers(run.task, run.critic, run.algo.policy, out_dir / "gt_cache",
                        f"{path} (mappo, seed {seed})")
    row.update(train_s=run.curves["time_s"][-1], transitions=steps * run.config.train.n_envs,
               updates=run.algo.updates, how=trained["trained"])
    return row


def benchmarl_python(given: str | None) -> tuple[str | None, str]:
    """The interpreter that has BenchMARL, or None and why not."""
    python = given or os.environ.get(ENV_PYTHON)
    if not python:
        return None, (f"no Python with BenchMARL given (--benchmarl-python or ${ENV_PYTHON}); "
                      "see this script's docstring for the environment it needs")
    probe = subprocess.run([python, "-c", "import benchmarl; print(benchmarl.__version__)"],
                           capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["no output"])[-1]
        return None, f"{python} cannot import benchmarl ({last})"
    return python, probe.stdout.strip()


# --------------------------------------------------------------------------------------------
# BenchMARL's MAPPO (the worker, in the environment that has BenchMARL)
# --------------------------------------------------------------------------------------------

def worker(seed: int, frames: int, out: Path, share_policy_params: bool) -> dict:
    """Train BenchMARL's MAPPO (its defaults but the module docstring's) and audit it; in the
    environment that has BenchMARL."""
    import benchmarl
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from benchmarl_env import (
        GROUP,
        BenchmarlCritic,
        BenchmarlPolicy,
        HjbcheckTask,
        check_environment,
    )

    torch.set_num_threads(1)
    task = tasks.make(TASK)
    dt = MAPPOConfig().train_dt
    env_error = check_environment(TASK, dt)
    config = ExperimentConfig.get_from_yaml()
    config.gamma = math.exp(-task.rho * dt)
    config.max_n_frames = frames
    config.loggers = ["csv"]
    config.render = False
    config.share_policy_params = share_policy_params
    config.save_folder = str(out)
    out.mkdir(parents=True, exist_ok=True)
    algorithm = MappoConfig.get_from_yaml()
    experiment = Experiment(task=HjbcheckTask.OSCILLATOR.get_task(config={"task": TASK, "dt": dt}),
                            algorithm_config=algorithm, model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(), seed=seed,
                            config=config)
    t0 = time.perf_counter()
    experiment.run()
    train_s = time.perf_counter() - t0
    row = audit_numbers(task, BenchmarlCritic(experiment.losses[GROUP]),
                        BenchmarlPolicy(experiment.policy, task), out / "gt_cache",
                        f"BenchMARL {benchmarl.__version__} MAPPO, seed {seed}")
    iters = config.get_max_n_iters(True)
    row.update(train_s=train_s, transitions=experiment.total_frames, iterations=iters,
               gradient_steps=iters * config.on_policy_n_minibatch_iters,
               benchmarl=benchmarl.__version__, gamma=config.gamma, env_error=env_error)
    return row


# --------------------------------------------------------------------------------------------
# The results file
# --------------------------------------------------------------------------------------------

def _stats(values) -> str:
    """mean +- standard error over seeds (and the range), or the one value where all agree."""
    v = [float(x) for x in values]
    if len(set(v)) == 1:
        return f"{v[0]:.4g}"
    se = statistics.stdev(v) / math.sqrt(len(v))
    return f"{statistics.mean(v):.4g} ± {se:.2g} [{min(v):.4g}, {max(v):.4g}]"


def _section(section: str, command: str, args, rows: dict, version: str, load,
             wall: float) -> str:
    seeds = sorted({s for per in rows.values() for s in per})
    hj, bm = rows["hjbcheck"], rows["benchmarl"]
    first = bm[seeds[0]]
    lines = [
        f"## {section}", "", f"Command: `{command}`", "",
        (f"An external anchor for hjbcheck's MAPPO (issue 21): BenchMARL {version}'s MAPPO "
         f"(github.com/facebookresearch/BenchMARL) trained on the oscillator behind a TorchRL "
         "environment (benchmarks/benchmarl_env.py, `OscillatorEnv`: hjbcheck's "
         f"Simulator at the fixed dt {MAPPOConfig().train_dt}, every agent observing the whole "
         "state as hjbcheck's MAPPO's default observation, the step reward R = integral_0^dt "
         "e^{-rho s} r ds that hjbcheck's MAPPO trains on, gamma = e^{-rho dt} = "
         f"{first['gamma']:.4f}, 50-step episodes ending at a time limit), against "
         f"`hjbcheck train oscillator --algo mappo --steps {args.steps}` (its defaults: fixed "
         f"dt {MAPPOConfig().train_dt}, {TrainConfig().n_envs} parallel episodes, "
         f"{args.steps * TrainConfig().n_envs} transitions), same seeds. BenchMARL: its "
         "defaults (mappo.yaml, base_experiment.yaml, mlp.yaml) except the budget "
         f"(max_n_frames {args.steps * TrainConfig().n_envs}, which BenchMARL rounds up to "
         f"whole batches: {first['iterations']} iterations of 6000 frames, "
         f"{first['transitions']} transitions, {first['gradient_steps']} gradient steps), "
         "gamma, csv logging, no rendering and "
         f"share_policy_params = {str(args.share_policy_params).lower()}"
         + ("" if args.share_policy_params else
            " (a shared actor on identical observations gives both agents one action at "
            "every state, u1(x) = u2(x), which the LQR law is not; one network per agent as "
            "hjbcheck's)") + "."),
        "",
        ("Both policies go through the same audit (hjbcheck.audit_critic, default settings: "
         "512 states of the \"trajectory\" distribution, seed 0; BenchMARL's policy as the "
         "numpy-facing policy (x, dt) -> u of its deterministic action, its critic the "
         "centralised V(state)). Policy error: relative L2 against the optimal law u*. Return "
         "gap: (J_LQR - J) / |J_LQR| of the mean discounted return from the audit's initial "
         "states against the LQR law u = clip(-Kx) on the same starts and dt draws, under the "
         "task's random dt U(0.01, 0.1) and at the training dt 0.05. Trivial baseline: the "
         "zero action's gap on the same rollouts. Training time: hjbcheck's trainer time_s "
         "(acting, stepping and updates), BenchMARL's wall time of Experiment.run (the same, "
         "with its one evaluation of 10 episodes). Mean ± standard error over seeds "
         "[min, max]; one process at a time, one torch thread, nice 10, on the shared 2-core "
         f"machine (load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the "
         f"start), {wall:.0f} s in all."), "",
        f"Code: {code_version()}.", "",
        "| implementation | " + " | ".join(h for _, h in METRICS) + " |",
        "|---|" + "---|" * len(METRICS)]
    for name, per in (("hjbcheck MAPPO", hj), (f"BenchMARL {version} MAPPO", bm)):
        lines.append(f"| {name} | " + " | ".join(
            _stats(per[s][k] for s in seeds) for k, _ in METRICS) + " |")
    zero = [hj[s]["zero_gap_lqr"] for s in seeds]
    zero_fixed = [hj[s]["zero_gap_lqr_fixed"] for s in seeds]
    lines += ["", (f"Zero action: return gap vs LQR {_stats(zero)} (random dt), "
                   f"{_stats(zero_fixed)} (dt 0.05); the audit's initial states are the "
                   "same for every run (seed 0), so it is one number."), "",
              "Per seed:", "",
              "| implementation | seed | " + " | ".join(h for _, h in METRICS)
              + " | return (random dt) | LQR return (random dt) | transitions |",
              "|---|---|" + "---|" * (len(METRICS) + 3)]
    for name, per in (("hjbcheck", hj), ("BenchMARL", bm)):
        for s in seeds:
            r = per[s]
            lines.append(f"| {name} | {s} | " + " | ".join(f"{r[k]:.4g}" for k, _ in METRICS)
                         + f" | {r['return']:.5g} | {r['lqr_return']:.5g} | "
                         f"{r['transitions']} |")
    lines += ["", ("Where the two MAPPOs' settings differ (hjbcheck's: MAPPOConfig and "
                   "TrainConfig defaults; BenchMARL's: its yaml defaults):"), "",
              "| setting | hjbcheck MAPPO | BenchMARL MAPPO |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in DIFFERENCES]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)))
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help="hjbcheck's environment steps; BenchMARL gets steps x n_envs "
                             "frames")
    parser.add_argument("--out-dir", default="runs/bench_benchmarl")
    parser.add_argument("--benchmarl-python", default=None,
                        help=f"a Python that has BenchMARL (default ${ENV_PYTHON})")
    parser.add_argument("--share-policy-params", action="store_true",
                        help="BenchMARL's default: one actor network shared by the agents")
    parser.add_argument("--no-write", action="store_true")
    # The worker's role (started by main in the environment that has BenchMARL).
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--result", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    out_dir = Path(args.out_dir)
    if args.worker:
        row = worker(args.seed, args.frames, out_dir, args.share_policy_params)
        write_text(Path(args.result), json.dumps(row, indent=1))
        return 0
    python, version = benchmarl_python(args.benchmarl_python)
    if python is None:
        print(f"skipped: {version}")
        return 0
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    load, t0 = os.getloadavg(), time.perf_counter()
    frames = args.steps * TrainConfig().n_envs
    rows: dict[str, dict] = {"hjbcheck": {}, "benchmarl": {}}
    for seed in seeds:
        rows["hjbcheck"][seed] = hjbcheck_mappo(seed, args.steps, out_dir)
        tag = "shared" if args.share_policy_params else "per-agent"
        bm_dir = out_dir / f"benchmarl-{tag}" / f"seed{seed}" / f"frames{frames}"
        result = bm_dir / "result.json"
        if not result.exists():
            cmd = [python, __file__, "--worker", "--seed", str(seed), "--frames", str(frames),
                   "--out-dir", str(bm_dir), "--result", str(result)]
            if args.share_policy_params:
                cmd.append("--share-policy-params")
            subprocess.run(cmd, check=True)
        rows["benchmarl"][seed] = json.loads(result.read_text())
        for name in rows:
            r = rows[name][seed]
            print(f"{name} seed {seed}: " + ", ".join(f"{k} {r[k]:.4g}" for k, _ in METRICS),
                  flush=True)
    section = SECTION_SHARED if args.share_policy_params else SECTION
    text = _section(section, command_line(__file__, argv), args, rows, version, load,
                    time.perf_counter() - t0)
    print(text)
    publish(section, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
