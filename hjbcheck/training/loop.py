"""`hjbcheck train`: Algorithm 1 of the paper (appendix "Training Algorithm") with a replay buffer.

One **environment step** advances `n_envs` parallel episodes (one batched Simulator) by one
decision step:

    dt ~ the task's law per episode     (U(task.dt_range); or the algorithm's fixed training
                                        dt, requirements.training_dt: the discrete-time
                                        baselines)
    u  = algo.act(x, dt, step, explore=True)    joint action of all agents, with exploration
    x', r, R, done = env.step(u, dt)    r the reward rate at the step start,
                                        R = integral_0^dt e^{-rho s} r ds, done: terminal
    replay <- (x, u, r, R, x', dt, done)  n_envs transitions
    updates_per_step x algo.update(minibatch, step)   model, critic and actor updates in one call

A method whose requirements name a sequence_length L gets, in every minibatch beside the
transitions, sequences of L consecutive transitions of one copy's episode that cross no episode
end (hjbcheck.algorithms.protocol.SEQUENCE_KEY; ReplayBuffer.sample_sequences).

The loop knows tasks and algorithms only through their protocols (hjbcheck.tasks.Task,
hjbcheck.algorithms.protocol.Algorithm; the algorithms it can train are those of
hjbcheck.algorithms.registry.ALGORITHMS): an analytic task is stepped through its environment
adapter (hjbcheck.tasks.environment), an environment task directly.

Each copy's episode lasts task.episode_steps steps, a time limit and not a terminal state
(terminal 0 in the replay), or ends earlier where the copy reaches a terminal state (tasks with
capabilities.terminations; terminal 1, the algorithm masks its bootstrap there). A copy whose
episode ended restarts alone (env.reset_copies); where all end together (every task without
terminations) all restart by one env.reset. Updates start once the buffer holds one
minibatch (and, for sequences, one sequence). `steps` (``--steps``) counts environment steps:
a run of N steps collects N * n_envs transitions and makes N * updates_per_step updates.

Every `eval_interval` steps (and at the first and the last) the deterministic policy is
evaluated on fixed seeded episodes of the task, the same for every run
(hjbcheck.training.evaluation): its discounted and undiscounted returns with their standard
errors are columns of that log row, and the progress line shows the last one beside the
exploring episodes' return. The evaluation steps an environment of its own and draws from no
generator of the training's, so a run trains the same weights with it as without.

Every `checkpoint_every` steps the run file is rewritten atomically with everything a resume
needs (algorithm state, replay buffer, simulator and torch RNG states, the episodes in flight,
the curve accumulators), so that a resumed run reproduces the uninterrupted one exactly. The
training curves (hjbcheck.training.curves) go into the run file and, every log row, into a CSV
beside it (run.csv); on a linear-quadratic task they carry the LQR probe's errors
(hjbcheck.training.probe). SIGINT (Ctrl-C) or SIGTERM finishes the step in progress,
checkpoints it and raises TrainingInterrupted; `hjbcheck train` then exits 130 (143) with the
command that resumes. A loss that is not finite (checked every step) or a weight or optimiser
state that is not (checked at every log row and before every checkpoint) raises
TrainingDiverged: nothing more is written, the run file keeps the last good checkpoint, and
`hjbcheck train` exits 3 (EXIT_DIVERGED) naming the loss or tensor and the step.
"""

from __future__ import annotations

import datetime
import math
import signal
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from hjbcheck import tasks
from hjbcheck.algorithms.protocol import SEQUENCE_KEY, check_requirements
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.support.config import first_difference, to_dict
from hjbcheck.support.errors import UserError
from hjbcheck.support.locks import exclusive_lock
from hjbcheck.support.progress import StepProgress
from hjbcheck.support.signals import StopAfterStep
from hjbcheck.tasks import Task
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.curves import append_row, curves_path, write_csv
from hjbcheck.training.evaluation import EVAL_PREFIX, Evaluator, default_interval, last_evaluation
from hjbcheck.training.probe import lqr_probe
from hjbcheck.training.replay import ReplayBuffer
from hjbcheck.training.runfile import Run, load_run, save_run, versions
from hjbcheck.training.tensorboard import ScalarLog, check_directory

__all__ = [
    "DEFAULT_STEPS",
    "EXIT_DIVERGED",
    "TrainingDiverged",
    "TrainingInterrupted",
    "train",
]

DEFAULT_STEPS = 5000
# `hjbcheck train`'s exit status when training diverged (docs/cli.md, "Exit statuses").
EXIT_DIVERGED = 3


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM stopped training after the step in progress, which was checkpointed.

    Attributes
    ----------
    signum : int
        The signal (signal.SIGINT or signal.SIGTERM).
    step : int
        The environment steps done and saved.
    out : Path
        The run file holding them.
    """

    def __init__(self, signum: int, step: int, out: Path):
        self.signum, self.step, self.out = signum, step, out
        super().__init__(f"{signal.Signals(signum).name} at step {step}; saved {out}")


class TrainingDiverged(Exception):
    """A loss, weight or optimiser state stopped being finite; nothing of it was saved.

    Attributes
    ----------
    step : int
        The environment step whose updates produced it.
    what : str
        The loss or tensor, and its value ("loss critic_res = nan").
    saved_step : int or None
        The step of the run file's last (good) checkpoint; None if none was written.
    out : Path
    """

    def __init__(self, step: int, what: str, saved_step: int | None, out: Path):
        self.step, self.what, self.saved_step, self.out = step, what, saved_step, out
        kept = (f"{out} keeps the last good checkpoint (step {saved_step})"
                if saved_step is not None else f"no checkpoint was written to {out} before it")
        super().__init__(f"training diverged at step {step}: {what}; {kept}; lower the "
                         "learning rates (algo.lr_*) or check the task's reward scale")


def _non_finite_tensor(state, prefix: str = "") -> str | None:
    """The dotted name of the first floating tensor in a nested state dict that holds a NaN
    or an infinity, with one bad value ("critic.net.0.weight = inf"); None if all are finite."""
    if isinstance(state, torch.Tensor):
        if state.is_floating_point() or state.is_complex():
            bad = ~torch.isfinite(state)
            if bool(bad.any()):
                return f"{prefix[:-1]} = {state[bad].flatten()[0].item()}"
        return None
    if isinstance(state, dict):
        for k, v in state.items():
            found = _non_finite_tensor(v, f"{prefix}{k}.")
            if found:
                return found
    return None


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _check_config(spec, config: RunConfig):
    if not isinstance(config.train, TrainConfig):
        raise UserError(f"config.train must be a TrainConfig, got {type(config.train).__name__}")
    cls = spec.config
    if not isinstance(config.algo, cls):
        raise UserError(f"algorithm {spec.name!r} needs a {cls.__name__}, got "
                        f"{type(config.algo).__name__}")
    spec.make_config(to_dict(config.algo))  # the variant must match the name


def _previous_run(out: Path, task, algo: str, config: RunConfig, seed: int, steps: int,
                  device) -> Run:
    """The run to resume, checked against the settings given now."""
    if not out.exists():
        raise UserError(f"--resume: {out} does not exist; start the run without --resume")
    previous = load_run(out, device=device)
    for what, had, now in (("algo", previous.algo_name, algo), ("seed", previous.seed, seed)):
        if had != now:
            raise UserError(f"--resume: the run has {what} {had!r}, not {now!r}")
    # Where a run logs is no setting of its training: --tensorboard may change on a resume.
    given, saved = to_dict(config), to_dict(previous.config)
    for settings in (given, saved):
        settings["train"].pop("tensorboard", None)
    diff = first_difference(task.params(), previous.task.params(), "task.") or \
        first_difference(given, saved)
    if diff:
        raise UserError(f"--resume: settings differ from the run's: {diff}")
    if previous.resume is None:
        raise UserError(f"--resume: {out} holds no training state to resume from")
    if steps < previous.steps:
        raise UserError(f"--resume: --steps {steps} is below the {previous.steps} steps done")
    return previous


def train(task: Task, algo: str, config: RunConfig | None = None, seed: int = 0,
          steps: int = DEFAULT_STEPS, out="run.pt", resume: bool = False, device="cpu",
          progress: bool = True, force: bool = False) -> Run:
    """Train `algo` on `task` for `steps` environment steps and save the run file `out`.

    Parameters
    ----------
    task : Task
        An analytic task (a Problem) or an environment task.
    algo : str
        A name in hjbcheck.algorithms.registry.ALGORITHMS.
    config : RunConfig, optional
        Train and algorithm settings (hjbcheck.training.config; defaults when None).
    seed : int
        Seeds the networks, the simulator (initial states, dt draws), exploration and replay
        sampling; the same seed gives identical weights.
    steps : int
        Total environment steps, counting those of a resumed run. Each advances all n_envs
        episodes by one decision step and is followed by updates_per_step updates.
    out : str or Path
        The run file; the curves go to the same name with suffix .csv
        (hjbcheck.training.curves.curves_path).
    resume : bool
        Continue the run in `out` from its last checkpoint; task, algo, seed and config must be
        those of the run. The result equals an uninterrupted run of `steps` steps.
    device : str or torch.device
        Where the networks and the replay buffer live.
    progress : bool
        Show a progress bar on stderr.
    force : bool
        Overwrite an existing `out` (otherwise an existing file is refused unless resuming).

    Returns
    -------
    Run
        The trained run, as `hjbcheck.training.runfile.load_run` would read it from `out`.

    Raises
    ------
    TrainingInterrupted
        On SIGINT or SIGTERM (in the main thread): the step in progress is finished and
        checkpointed to `out` first, so that ``resume=True`` continues it.
    TrainingDiverged
        When a loss, weight or optimiser state stops being finite; `out` keeps the last good
        checkpoint (or does not exist, if none was written).
    """
    spec = get_algorithm(algo)
    config = config or RunConfig(train=TrainConfig(), algo=spec.make_config())
    _check_config(spec, config)
    out = Path(out)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise UserError(f"steps must be a positive integer, got {steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise UserError(f"seed must be an integer in [0, 2^63), got {seed!r}")  # numpy, torch
    if resume and force:
        raise UserError("--resume and --force contradict each other; pick one")
    if out.is_dir():
        raise UserError(f"{out} is a directory; --out needs a file name such as run.pt")
    if out.exists() and not (resume or force):
        raise UserError(f"{out} exists; pass --resume to continue it or --force to overwrite it")
    if resume and not out.exists():
        raise UserError(f"--resume: {out} does not exist; start the run without --resume")
    device = torch.device(device)
    if config.train.tensorboard is not None:
        check_directory(config.train.tensorboard)

    with _exclusive(out):
        # Again under the lock: another run may have written `out` since the check above.
        if out.exists() and not (resume or force):
            raise UserError(f"{out} exists; pass --resume to continue it or --force to "
                            "overwrite it")
        previous = _previous_run(out, task, algo, config, seed, steps, device) if resume else None
        # Every matrix of the simulator and the probe is tiny (n + m <= a few dozen): BLAS
        # threads only add synchronisation, which on a loaded machine makes expm ~25x slower.
        with threadpool_limits(limits=1, user_api="blas"):
            trainer = _Trainer(task, spec, config, seed, out, device, previous)
            trainer.run(steps, progress)
    return Run(task=task, algo_name=algo, algo=trainer.agent, config=config, seed=seed,
               steps=trainer.step, curves=trainer.curves, versions=versions(),
               created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               path=out, device=str(device))


def _exclusive(out: Path):
    """An advisory lock on `out` while training (a lock file .NAME.lock beside it), so that a
    second `hjbcheck train` into the same file refuses instead of interleaving its checkpoints
    and curves with this one's."""
    lock = out.with_name(f".{out.name}.lock")
    return exclusive_lock(lock, f"another process is training into {out} (it holds {lock}); "
                                    "wait for it to end or choose another --out",
                              guards=(out, curves_path(out)))  # a killed run's temporaries


class _Trainer:
    """The state of a training run (all of it goes into a checkpoint) and Algorithm 1's loop."""

    def __init__(self, task, spec, config: RunConfig, seed: int, out: Path, device,
                 previous: Run | None):
        self.task, self.spec, self.config, self.seed, self.out = task, spec, config, seed, out
        self.device = device
        tc, ac = config.train, config.algo
        n = tc.n_envs
        torch.manual_seed(seed)  # for algorithms that draw from the global RNG
        self.agent = previous.algo if previous else spec.build(task, ac, seed=seed, device=device)
        check_requirements(spec.name, self.agent.requirements, task)
        self.fixed_dt = self.agent.requirements.training_dt
        self.on_policy = self.agent.requirements.on_policy
        self.sequences = self.agent.requirements.sequence_length
        if self.on_policy and self.sequences is not None:
            raise UserError(f"{spec.name}: an on-policy method gets its whole rollout, not "
                            "replay sequences")
        if self.on_policy and (tc.updates_per_step != 1 or ac.replay_size % n):
            raise UserError(f"{spec.name} updates once per rollout of algo.replay_size "
                            f"transitions: it needs train.updates_per_step = 1 and a replay_size "
                            f"that is a multiple of train.n_envs ({n})")
        self.env = tasks.environment(task, seed=seed, integrator=tc.integrator)
        self.buffer = ReplayBuffer(ac.replay_size, task.state_dim, task.action_dim, seed=seed,
                                   device=device)
        self.probe = lqr_probe(task, tc.probe_states)
        self.eval_interval = default_interval(task) if tc.eval_interval is None \
            else tc.eval_interval
        self.evaluator = Evaluator(task, tc.eval_episodes, tc.integrator) \
            if self.eval_interval else None
        self.last_eval = math.nan  # the last evaluation's discounted return (progress line)
        self.scalars = ScalarLog(tc.tensorboard) if tc.tensorboard is not None else None
        self.step, self.updates, self.time_s = 0, 0, 0.0
        # The episodes in flight: states, step within each copy's episode, return and time
        # so far.
        self.x = np.zeros((n, task.state_dim))
        self.episode_step = np.zeros(n, dtype=np.int64)
        self.episode_return, self.episode_time = np.zeros(n), np.zeros(n)
        # Accumulators of the current log row.
        # Per key: an algorithm may report a loss only on some updates (VIP's delayed actor).
        self.loss_sums: dict[str, float] = {}
        self.loss_counts: dict[str, int] = {}
        self.returns: list[float] = []
        self.last_losses: dict = {}
        self.curves: dict = {}
        if previous is not None:
            try:
                self._restore(previous)
                self._check_restored()
            except Exception as exc:  # noqa: BLE001  whatever a damaged training state raises
                text = " ".join(str(exc).split())[:200] or type(exc).__name__
                raise UserError(f"--resume: {out}: its training state is damaged ({text}); "
                                "start the run again without --resume") from None

    # -- checkpoints ------------------------------------------------------------------------
    def _restore(self, previous: Run) -> None:
        r = previous.resume
        assert r is not None  # _previous_run refuses a run without training state
        self.buffer.load_state_dict(r["replay"])
        self.env.set_random_state(r["simulator_rng"])
        torch.set_rng_state(r["torch_rng"].cpu())
        if self.device.type == "cuda" and "cuda_rng" in r:
            torch.cuda.set_rng_state(r["cuda_rng"].cpu(), self.device)
        self.step, self.updates, self.time_s = previous.steps, int(r["updates"]), float(r["time_s"])
        self.x = r["x"].cpu().numpy()
        self.env.set_state(self.x)
        # One step for all copies in run files from before per-copy episodes.
        saved = torch.as_tensor(r["episode_step"]).cpu().numpy().astype(np.int64)
        self.episode_step = np.broadcast_to(saved, (self.config.train.n_envs,)).copy()
        self.episode_return = r["episode_return"].cpu().numpy()
        self.episode_time = r["episode_time"].cpu().numpy()
        self.loss_sums = dict(r["loss_sums"])
        counts = r["loss_counts"]  # one count for every key in run files before per-key counts
        self.loss_counts = dict(counts) if isinstance(counts, dict) else \
            dict.fromkeys(self.loss_sums, int(counts))
        self.returns, self.last_losses = list(r["returns"]), dict(r["last_losses"])
        self.curves = {k: list(v) for k, v in previous.curves.items()}
        # The previous budget's closing evaluation: a run extended past it (a larger --steps)
        # must log what the uninterrupted run logs, which evaluates there only on its grid.
        steps = self.curves.get("step", [])
        if steps and steps[-1] and not (self.eval_interval and steps[-1] % self.eval_interval == 0):
            for key in self.curves:
                if key.startswith(EVAL_PREFIX):
                    self.curves[key][-1] = math.nan
        self.last_eval = last_evaluation(self.curves)

    def _check_restored(self) -> None:
        """ValueError unless the restored episodes and buffer fit this run's settings."""
        n, dim = self.config.train.n_envs, self.task.state_dim
        shapes = {"x": (self.x.shape, (n, dim)),
                  "episode_return": (self.episode_return.shape, (n,)),
                  "episode_time": (self.episode_time.shape, (n,))}
        for name, (got, want) in shapes.items():
            if tuple(got) != want:
                raise ValueError(f"{name} has shape {tuple(got)}, not {want}")
        if not np.all((0 <= self.episode_step) & (self.episode_step < self.task.episode_steps)):
            raise ValueError(f"episode_step {self.episode_step} outside the episode")
        if not (0 <= self.buffer.pos < self.buffer.capacity and self.buffer.size >= 0):
            raise ValueError(f"replay position {self.buffer.pos} outside the buffer")
        if not np.isfinite(self.x).all():
            raise ValueError("the episodes' states are not finite")
        numbers = [*self.returns, *self.loss_sums.values(), *self.loss_counts.values(),
                   *self.last_losses.values(), *(v for c in self.curves.values() for v in c)]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in numbers):
            raise ValueError("the curves or their accumulators hold values that are not numbers")
        if set(self.loss_counts) != set(self.loss_sums):
            raise ValueError("the loss sums and counts name different losses")
        if len({len(c) for c in self.curves.values()}) > 1 or "step" not in self.curves:
            raise ValueError("the curves have no step column or columns of different lengths")

    def checkpoint(self) -> None:
        """Rewrite the run file (atomically) with the weights and everything a resume needs."""
        resume = {
            "replay": self.buffer.state_dict(),
            "simulator_rng": self.env.random_state(),
            "torch_rng": torch.get_rng_state(),
            "updates": self.updates, "time_s": self.time_s,
            "x": torch.as_tensor(self.x), "episode_step": torch.as_tensor(self.episode_step),
            "episode_return": torch.as_tensor(self.episode_return),
            "episode_time": torch.as_tensor(self.episode_time),
            "loss_sums": dict(self.loss_sums), "loss_counts": self.loss_counts,
            "returns": list(self.returns), "last_losses": dict(self.last_losses),
        }
        if self.device.type == "cuda":
            resume["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        save_run(self.out, task=self.task, algo_name=self.spec.name, algo=self.agent,
                 config=self.config, seed=self.seed, steps=self.step, curves=self.curves,
                 resume=resume)

    # -- curves -----------------------------------------------------------------------------
    def log_row(self, evaluate: bool) -> dict:
        """Append a row to the curves (and run.csv), with an evaluation of the deterministic
        policy if `evaluate`, and reset the row's accumulators."""
        n = self.config.train.n_envs
        row = {"step": self.step, "transitions": self.step * n, "updates": self.updates,
               "time_s": self.time_s,
               "return_discounted": float(np.mean(self.returns)) if self.returns else math.nan}
        for k, total in self.loss_sums.items():
            row[f"loss/{k}"] = total / self.loss_counts[k]
        if self.probe is not None:
            row.update(self.probe.errors(self.agent))
        if evaluate and self.evaluator is not None:
            evaluation = self.evaluator(self.agent)
            row.update(evaluation.columns())
            self.last_eval = evaluation.return_discounted
        append_row(self.curves, row)
        self.loss_sums, self.loss_counts, self.returns = {}, {}, []
        write_csv(curves_path(self.out), self.curves)
        if self.scalars is not None:
            self.scalars.write(row)
        return row

    # -- Algorithm 1 ------------------------------------------------------------------------
    def env_step(self) -> None:
        """Advance every episode by one decision step, store the transitions, then update."""
        task, tc, ac = self.task, self.config.train, self.config.algo
        n, dtype = tc.n_envs, torch.get_default_dtype()
        start = self.episode_step == 0
        if start.all():
            self.x = self.env.reset(n)
        elif start.any():
            self.x = self.env.reset_copies(start)
        self.episode_return[start] = 0.0
        self.episode_time[start] = 0.0
        x = self.x
        dt = self.env.draw_dt(n) if self.fixed_dt is None else np.full(n, float(self.fixed_dt))
        with torch.no_grad():
            u = self.agent.act(torch.as_tensor(x, dtype=dtype, device=self.device),
                               torch.as_tensor(dt, dtype=dtype, device=self.device), self.step,
                               explore=True)
        u = task.clip_action(u.detach().cpu().double().numpy())
        s = self.env.step(u, dt)
        # s.dt: the interval run (shorter where a copy reached a terminal state in it).
        # An episode's return is its discounted reward integral from the episode start.
        self.episode_return += np.exp(-task.rho * self.episode_time) * s.discounted_reward
        self.episode_time += s.dt
        self.x = s.x_next
        self.episode_step += 1
        # A time limit (no terminal state) or a terminal state ends a copy's episode.
        ended = s.terminal | (self.episode_step == task.episode_steps)
        self.buffer.add(x=x, u=u, r=s.reward_rate, R=s.discounted_reward, x_next=s.x_next,
                        dt=s.dt, terminal=s.terminal, end=ended)
        self.returns.extend(self.episode_return[ended].tolist())
        self.episode_step[ended] = 0
        if self.on_policy:  # the whole rollout once it fills the buffer
            batches = [self.buffer.drain()] if len(self.buffer) == ac.replay_size else []
        else:
            ready = len(self.buffer) >= ac.batch_size and (
                self.sequences is None or len(self.buffer.sequence_starts(self.sequences, n)))
            batches = [self.minibatch() for _ in range(tc.updates_per_step)] if ready else []
        for batch in batches:
            losses = self.agent.update(batch, self.step)
            self.updates += 1
            self.last_losses = {k: float(v) for k, v in losses.items()}
            for k, v in self.last_losses.items():
                self.loss_sums[k] = self.loss_sums.get(k, 0.0) + v
                self.loss_counts[k] = self.loss_counts.get(k, 0) + 1
        self.step += 1

    def minibatch(self) -> dict:
        """A replay sample of batch_size transitions and, for a method that asks for them,
        its sequences (SEQUENCE_KEY)."""
        batch = self.buffer.sample(self.config.algo.batch_size)
        if self.sequences is not None:
            batch[SEQUENCE_KEY] = self.buffer.sample_sequences(
                self.agent.requirements.sequence_batch, self.sequences, self.config.train.n_envs)
        return batch

    def check_finite(self, weights: bool, saved_step: int | None) -> None:
        """Raise TrainingDiverged if a loss of this step (its last update's, or any update's
        since the last log row through the row's sums) is not finite, or, with `weights`, if
        a weight or optimiser state is not."""
        losses = {**{k: v / self.loss_counts[k] for k, v in self.loss_sums.items()},
                  **self.last_losses}
        bad = next((f"loss {k} = {v}" for k, v in losses.items() if not math.isfinite(v)), None)
        if bad is None and weights:
            tensor = _non_finite_tensor(self.agent.state_dict())
            bad = f"the tensor {tensor}" if tensor else None
        if bad is not None:
            raise TrainingDiverged(self.step, bad, saved_step, self.out)

    def run(self, steps: int, progress: bool) -> None:
        """Run to `steps`; on SIGINT or SIGTERM finish the step in progress, checkpoint it and
        raise TrainingInterrupted."""
        tc = self.config.train
        bar = StepProgress(f"train {self.spec.name} {self.task.name}", self.step, steps, progress)
        # The run file's last checkpoint: a resumed run's, or none yet.
        good: int | None = self.step if self.curves else None
        shown = self.log_row(evaluate=True) if not self.curves else {}  # the untrained networks
        saved = -1
        try:
            with StopAfterStep() as stop:
                while self.step < steps:
                    t0 = time.perf_counter()
                    self.env_step()
                    self.time_s += time.perf_counter() - t0
                    # An evaluation is a log row's: at its interval and at the last step.
                    evaluate = bool(self.eval_interval) and (
                        self.step % self.eval_interval == 0 or self.step == steps)
                    logged = self.step % tc.log_every == 0 or self.step == steps or evaluate
                    due = self.step % tc.checkpoint_every == 0 or self.step == steps
                    self.check_finite(weights=logged or due, saved_step=good)
                    if logged:
                        shown = self.log_row(evaluate)
                    if due:
                        self.checkpoint()
                        saved = good = self.step
                    info = {"eval return": self.last_eval,
                            "explore return": shown.get("return_discounted", math.nan),
                            "probe grad err": shown.get("grad_rel_l2_lqr", math.nan),
                            **self.last_losses}
                    bar.show(self.step, info, log_row=logged)
                    if stop.signum is not None:
                        if saved != self.step:
                            self.checkpoint()
                        raise TrainingInterrupted(stop.signum, self.step, self.out)
        finally:
            bar.close()
            if self.scalars is not None:
                self.scalars.close()
