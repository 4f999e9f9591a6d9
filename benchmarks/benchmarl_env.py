"""hjbcheck's oscillator as a BenchMARL task, and BenchMARL's trained MAPPO as hjbcheck's policy
and critic: the worker side of benchmarks/bench_benchmarl_anchor.py (its docstring says what
the environment is and why).

Imports BenchMARL, torchrl and tensordict at the top: it runs only in the environment that has
BenchMARL (torchrl < 0.12), never in the project's. BenchMARL pickles its task, so the classes
live at module level and the task's settings are its config: {"task": hjbcheck task name,
"dt": the fixed decision interval}.
"""

from __future__ import annotations

import numpy as np
import torch
from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hjbcheck import tasks

GROUP = "agents"


def agent_blocks(task) -> list[list[int]]:
    """Agent i's action coordinates, task.agent_actions[i]; BenchMARL's one group needs equal
    sizes."""
    blocks = [list(a) for a in task.agent_actions]
    if len({len(b) for b in blocks}) != 1:
        raise SystemExit(f"BenchMARL's agent group needs agents with equal action sizes; "
                         f"{task.name} has {blocks}")
    return blocks


class OscillatorEnv(EnvBase):
    """`num_envs` copies of hjbcheck's task as a batched TorchRL environment at the fixed dt.

    Keys: ("agents", "observation") (num_envs, n_agents, n), every agent the whole state x;
    "state" (num_envs, n), the critic's input; ("agents", "action") (num_envs, n_agents, m_i)
    in [-u_max, u_max]; ("agents", "reward") (num_envs, n_agents, 1), the step's
    R = integral_0^dt e^{-rho s} r ds to every agent; done = terminated | truncated, truncated
    after task.episode_steps steps.

    Parameters
    ----------
    task_name : str
        The hjbcheck task (hjbcheck.tasks.make).
    dt : float
        The fixed decision interval.
    num_envs : int
        Copies stepped together (the batch size).
    seed : int or None
        Seeds the initial states (the Simulator's generator; None: 0).
    """

    def __init__(self, task_name: str, dt: float, num_envs: int, seed: int | None):
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.task, self.dt, self.num_envs = tasks.make(task_name), float(dt), num_envs
        task, b = self.task, (num_envs,)
        self.blocks = agent_blocks(task)
        k, m_i, n = task.n_agents, len(self.blocks[0]), task.state_dim
        u_max = torch.as_tensor(np.asarray(task.u_max, dtype=float)[self.blocks],
                                dtype=torch.float32).expand(*b, k, m_i)
        self.observation_spec = Composite({
            GROUP: Composite({"observation": Unbounded(shape=(*b, k, n))}, shape=(*b, k)),
            "state": Unbounded(shape=(*b, n))}, shape=b)
        self.action_spec = Composite({GROUP: Composite(
            {"action": Bounded(low=-u_max, high=u_max, shape=(*b, k, m_i))}, shape=(*b, k))},
            shape=b)
        self.reward_spec = Composite({GROUP: Composite(
            {"reward": Unbounded(shape=(*b, k, 1))}, shape=(*b, k))}, shape=b)
        self._set_seed(seed)
        self.x = np.zeros((num_envs, n))
        self.steps = np.zeros(num_envs, dtype=np.int64)

    def _set_seed(self, seed: int | None):
        self.simulator = tasks.Simulator(self.task, seed=0 if seed is None else int(seed),
                                         fixed_dt=self.dt)

    def _observed(self, flags: dict, reward: torch.Tensor | None = None) -> TensorDict:
        x = torch.as_tensor(self.x, dtype=torch.float32)
        k = self.task.n_agents
        group = {"observation": x[:, None, :].expand(-1, k, -1).clone()}
        if reward is not None:  # the step's R to every agent
            group["reward"] = reward[:, None, None].expand(-1, k, 1).clone()
        # The group's entries have the agent dimension in their batch size, as the specs.
        return TensorDict({**flags, "state": x,
                           GROUP: TensorDict(group, batch_size=(self.num_envs, k))},
                          batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs):
        rows = np.ones(self.num_envs, dtype=bool)
        if tensordict is not None and "_reset" in tensordict:
            rows = tensordict["_reset"].reshape(self.num_envs).cpu().numpy()
        self.x[rows] = self.simulator.reset(int(rows.sum()))
        self.steps[rows] = 0
        false = torch.zeros((self.num_envs, 1), dtype=torch.bool)
        return self._observed({"done": false, "terminated": false.clone(),
                               "truncated": false.clone()})

    def _step(self, tensordict):
        task = self.task
        a = tensordict[GROUP, "action"].detach().double().cpu().numpy()
        u = np.zeros((self.num_envs, task.action_dim))
        for i, b in enumerate(self.blocks):
            u[:, b] = a[:, i, :]
        s = self.simulator.step(self.x, task.clip_action(u), np.full(self.num_envs, self.dt))
        self.x = s.x_next
        self.steps += 1
        terminated = torch.as_tensor(np.asarray(s.terminal, dtype=bool))[:, None]
        truncated = torch.as_tensor(self.steps >= task.episode_steps)[:, None]
        return self._observed({"done": terminated | truncated, "terminated": terminated,
                               "truncated": truncated},
                              torch.as_tensor(s.discounted_reward, dtype=torch.float32))


class HjbcheckTaskClass(TaskClass):
    """BenchMARL's TaskClass of an hjbcheck task (config {"task": name, "dt": dt})."""

    def get_env_fun(self, num_envs, continuous_actions, seed, device):
        task, dt = self.config["task"], self.config["dt"]
        return lambda: OscillatorEnv(task, dt, num_envs, seed)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env) -> bool:
        return False

    def max_steps(self, env) -> int:
        return env.task.episode_steps

    def group_map(self, env):
        return {GROUP: [f"agent_{i}" for i in range(env.task.n_agents)]}

    def observation_spec(self, env):
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        return spec

    def info_spec(self, env):
        return None

    def state_spec(self, env):
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env):
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env):
        return None

    @staticmethod
    def env_name() -> str:
        return "hjbcheck"


class HjbcheckTask(Task):
    """hjbcheck's tasks as BenchMARL's Task enum (only the oscillator is used)."""

    OSCILLATOR = None

    @staticmethod
    def associated_class():
        return HjbcheckTaskClass


class BenchmarlPolicy(torch.nn.Module):
    """BenchMARL's trained policy as hjbcheck's policy (x, dt) -> u (M, m): every agent observes
    x, BenchMARL's deterministic action (the TanhNormal's tanh of its mean, scaled to the
    bounds), each agent's block at task.agent_actions; dt is not an input of the policy.

    Parameters
    ----------
    policy : TensorDictModule
        The experiment's policy (Experiment.policy).
    task : Task
        The hjbcheck task it was trained on.
    """

    def __init__(self, policy, task):
        super().__init__()
        self.policy, self.task = policy, task
        order = [j for b in agent_blocks(task) for j in b]
        self.joint = np.argsort(order).tolist()

    def forward(self, x, dt):
        x = x.float()
        td = TensorDict({GROUP: {"observation": x[:, None, :].expand(
            -1, self.task.n_agents, -1)}}, batch_size=[len(x)])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            a = self.policy(td)[GROUP, "action"]
        return a.reshape(len(x), -1)[:, self.joint]


class BenchmarlCritic(torch.nn.Module):
    """BenchMARL's trained centralised critic V(state) (M,): the loss module's critic with the
    loss's (trained) parameters, the shared critic's one output.

    Parameters
    ----------
    loss : ClipPPOLoss
        The experiment's loss of the agent group (Experiment.losses["agents"]).
    """

    def __init__(self, loss):
        super().__init__()
        self.loss = loss

    def forward(self, x):
        td = TensorDict({"state": x.float()}, batch_size=[len(x)])
        with self.loss.critic_network_params.to_module(self.loss.critic_network):
            return self.loss.critic_network(td)[GROUP, "state_value"][:, 0, 0]


def check_environment(task_name: str, dt: float, copies: int = 16, seed: int = 0) -> float:
    """The largest relative difference between the discounted return sum_k gamma^k R_k of the
    LQR law u = clip(-Kx) through `OscillatorEnv` (one episode) and hjbcheck's rollout engine
    (hjbcheck.tasks.rollout.rollout at the fixed dt) from the same initial states: what
    BenchMARL's discounting of the environment's rewards computes is the return hjbcheck
    audits. SystemExit above 1e-6 (float32 rewards)."""
    from analytic import lqr
    from hjbcheck.tasks.rollout import DtLaw, rollout

    env = OscillatorEnv(task_name, dt, copies, seed)
    task = env.task
    solution = lqr.solve_problem(task)

    def law(x, step_dt=None):
        return task.clip_action(solution.control(x))

    td = env.reset()
    x0 = td["state"].double().numpy().copy()
    gamma, ours = np.exp(-task.rho * dt), np.zeros(copies)
    for k in range(task.episode_steps):
        u = law(td["state"].double().numpy())
        td[GROUP, "action"] = torch.as_tensor(u[:, np.concatenate(env.blocks)],
                                              dtype=torch.float32).reshape(copies, -1, 1)
        td = env.step(td)["next"]
        ours += gamma ** k * td[GROUP, "reward"][:, 0, 0].double().numpy()
    if not bool(td["done"].all()):
        raise SystemExit("OscillatorEnv: the episode did not end after task.episode_steps")
    theirs = rollout(tasks.environment(task, seed=seed), law, x0, seed=seed,
                     steps=task.episode_steps, law=DtLaw(dt)).returns
    error = float(np.max(np.abs(ours - theirs) / np.abs(theirs)))
    if error > 1e-6:
        raise SystemExit(f"OscillatorEnv's discounted return differs from hjbcheck's rollout "
                         f"by {error:.3g} (relative)")
    return error
