"""Every subcommand refuses a bad option value: exit 2, one line on stderr, nothing written.

One table: (command line, words the message must contain). The bad paths of --out are in
tests/test_bad_paths.py; this table holds the values. Each case runs `hjbcheck.cli.main` in this
process; the directory is compared before and after, so a command that wrote anything (a
partial run file, a CSV, an audit directory) before refusing fails its case.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import signal
from pathlib import Path

import pytest
from conftest import run_serial

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

TRAIN = ["train", "oscillator", "--algo", "vip", "--steps", "3", "--out", "new/run.pt",
         "--quiet"]
GT = ["groundtruth", "oscillator", "--states", "3", "--out", "new/gt.npz"]
AUDIT = ["audit", "run.pt", "--out", "new/audit", "--no-cache"]
ENV = ["audit", "env.pt", "--out", "new/audit"]  # a tiny mpe-spread run: the Monte-Carlo audit
FIG = ["figures", "run.pt", "--out", "new/figs"]
STUDY = ["study", "s.toml", "--out", "new/study"]

# (case, argv, words in the message)
CASES = [
    # train
    ("train: unknown task", ["train", "nope", *TRAIN[2:]], "unknown task 'nope'"),
    ("train: unknown algorithm", [*TRAIN[:3], "nope", *TRAIN[4:]], "invalid choice: 'nope'"),
    ("train: --steps 0", [*TRAIN[:5], "0", *TRAIN[6:]], "steps"),
    ("train: --steps -5", [*TRAIN[:5], "-5", *TRAIN[6:]], "steps"),
    ("train: --steps not a number", [*TRAIN[:5], "many", *TRAIN[6:]], "--steps"),
    ("train: --seed not a number", [*TRAIN, "--seed", "x"], "--seed"),
    ("train: --seed negative", [*TRAIN, "--seed", "-1"], "seed"),
    ("train: --seed beyond 64 bits", [*TRAIN, "--seed", str(2**70)], "seed"),
    ("train: unknown preset", [*TRAIN, "--preset", "nope"], "invalid choice"),
    ("train: --device", [*TRAIN, "--device", "tpu9"], "device"),
    ("train: --threads 0", [*TRAIN, "--threads", "0"], "--threads"),
    ("train: --threads not a number", [*TRAIN, "--threads", "x"], "--threads"),
    ("train: missing --config", [*TRAIN, "--config", "missing.toml"], "missing.toml"),
    ("train: --config not TOML", [*TRAIN, "--config", "bad.toml"], "bad.toml"),
    ("train: --set without =", [*TRAIN, "--set", "algo.lr_critic"], "algo.lr_critic"),
    ("train: --set unknown section", [*TRAIN, "--set", "nope.x=1"], "nope"),
    ("train: --set unknown key", [*TRAIN, "--set", "algo.nope=1"], "algo.nope"),
    ("train: --set bad type", [*TRAIN, "--set", "algo.lr_critic=fast"], "algo.lr_critic"),
    ("train: --set bad TOML", [*TRAIN, "--set", "algo.critic_hidden=[8,"], "critic_hidden"),
    ("train: zero envs", [*TRAIN, "--set", "train.n_envs=0"], "n_envs"),
    ("train: negative batch", [*TRAIN, "--set", "algo.batch_size=-1"], "batch_size"),
    ("train: zero replay", [*TRAIN, "--set", "algo.replay_size=0"], "replay"),
    ("train: empty widths", [*TRAIN, "--set", "algo.critic_hidden=[]"], "critic_hidden"),
    ("train: negative learning rate", [*TRAIN, "--set", "algo.lr_critic=-1e-3"], "lr_critic"),
    ("train: NaN learning rate", [*TRAIN, "--set", "algo.lr_critic=nan"], "lr_critic"),
    ("train: unknown integrator", [*TRAIN, "--set", "train.integrator=magic"], "integrator"),
    ("train: dt_min > dt_max", [*TRAIN, "--task-set", "dt_range=[0.1, 0.01]"], "dt_range"),
    ("train: negative dt", [*TRAIN, "--task-set", "dt_range=[-0.1, 0.1]"], "dt_range"),
    ("train: zero dt", [*TRAIN, "--task-set", "dt_range=[0, 0]"], "dt_range"),
    ("train: empty dt range", [*TRAIN, "--task-set", "dt_range=[]"], "dt_range"),
    ("train: dt range of one", [*TRAIN, "--task-set", "dt_range=[0.1]"], "dt_range"),
    ("train: dt range of text", [*TRAIN, "--task-set", "dt_range=fast"], "dt_range"),
    ("train: negative rho", [*TRAIN, "--task-set", "rho=-1"], "rho"),
    ("train: rho not a number", [*TRAIN, "--task-set", "rho=abc"], "rho"),
    ("train: unknown task parameter", [*TRAIN, "--task-set", "nope=1"], "nope"),
    ("train: zero agents", [*TRAIN, "--task-set", "n_agents=0"], "n_agents"),
    ("train: --resume of nothing", [*TRAIN, "--resume"], "does not exist"),
    ("train: --resume and --force", [*TRAIN, "--resume", "--force"], "--resume"),
    # groundtruth
    ("groundtruth: unknown task", ["groundtruth", "nope", *GT[2:]], "unknown task 'nope'"),
    ("groundtruth: zero states", [*GT[:3], "0", *GT[4:]], "states"),
    ("groundtruth: negative states", [*GT[:3], "-4", *GT[4:]], "states"),
    ("groundtruth: states not a number", [*GT[:3], "x", *GT[4:]], "--states"),
    ("groundtruth: unknown distribution", [*GT, "--dist", "moon"], "invalid choice"),
    ("groundtruth: unknown method", [*GT, "--method", "guess"], "invalid choice"),
    ("groundtruth: zero processes", [*GT, "--processes", "0"], "processes"),
    ("groundtruth: dt_min > dt_max", [*GT, "--task-set", "dt_range=[0.1, 0.01]"], "dt_range"),
    ("groundtruth: negative dt", [*GT, "--task-set", "dt_range=[-1, 0.1]"], "dt_range"),
    ("groundtruth: negative rho", [*GT, "--task-set", "rho=-0.5"], "rho"),
    ("groundtruth: bad --set", [*GT, "--set", "algo.x=1"], "algo.x"),
    ("groundtruth: --threads 0", [*GT, "--threads", "0"], "--threads"),
    ("groundtruth: --seed negative", [*GT, "--seed", "-1"], "seed"),
    # audit (of a real run file, run.pt in the case's directory)
    ("audit: zero states", [*AUDIT, "--states", "0"], "states"),
    ("audit: negative states", [*AUDIT, "--states", "-16"], "states"),
    ("audit: more states than memory", [*AUDIT, "--states", str(10**12)], "out of memory"),
    ("audit: states not a number", [*AUDIT, "--states", "x"], "--states"),
    ("audit: empty dt grid", [*AUDIT, "--dt-grid", ""], "--dt-grid"),
    ("audit: dt grid of text", [*AUDIT, "--dt-grid", "a,b"], "--dt-grid"),
    ("audit: negative dt", [*AUDIT, "--dt-grid", "-0.1,0.1"], "dt"),
    ("audit: zero dt", [*AUDIT, "--dt-grid", "0"], "dt"),
    ("audit: NaN dt", [*AUDIT, "--dt-grid", "nan"], "dt"),
    ("audit: slice of one", [*AUDIT, "--slice", "0"], "--slice"),
    ("audit: slice of text", [*AUDIT, "--slice", "a,b"], "--slice"),
    ("audit: slice out of range", [*AUDIT, "--slice", "0,9"], "slice"),
    ("audit: slice negative", [*AUDIT, "--slice", "-1,0"], "slice"),
    ("audit: slice twice one axis", [*AUDIT, "--slice", "1,1"], "slice"),
    ("audit: slice resolution 0", [*AUDIT, "--slice-resolution", "0"], "resolution"),
    ("audit: unknown threshold", [*AUDIT, "--threshold", "nope=1"], "nope"),
    ("audit: threshold not a number", [*AUDIT, "--threshold", "gradient_rel_l2=x"],
     "gradient_rel_l2"),
    ("audit: --device", [*AUDIT, "--device", "tpu9"], "device"),
    ("audit: --threads 0", [*AUDIT, "--threads", "0"], "--threads"),
    ("audit: --seed negative", [*AUDIT, "--seed", "-1"], "seed"),
    ("audit: missing --compare", [*AUDIT, "--compare", "missing.pt"], "missing.pt"),
    ("audit: --model-dts of an analytic run", [*AUDIT, "--model-dts", "0.1"],
     "apply to environment tasks"),
    # audit of an environment task (the Monte-Carlo audit and the model-based sections)
    ("audit env: empty --model-dts", [*ENV, "--model-dts", ""], "--model-dts"),
    ("audit env: negative --model-dts", [*ENV, "--model-dts", "0.05,-0.1"], "--model-dts"),
    ("audit env: zero --model-dts", [*ENV, "--model-dts", "0"], "--model-dts"),
    ("audit env: --model-dts of text", [*ENV, "--model-dts", "a,b"], "--model-dts"),
    ("audit env: NaN --model-dts", [*ENV, "--model-dts", "nan"], "--model-dts"),
    ("audit env: --model-dts past the horizon", [*ENV, "--model-dts", "1e9"], "--model-dts"),
    ("audit env: empty --sweep-dt", [*ENV, "--sweep-dt", ""], "--sweep-dt"),
    ("audit env: negative --sweep-dt", [*ENV, "--sweep-dt", "-0.1"], "--sweep-dt"),
    ("audit env: zero --sweep-dt", [*ENV, "--sweep-dt", "0,0.1"], "--sweep-dt"),
    ("audit env: --sweep-dt of text", [*ENV, "--sweep-dt", "fast"], "--sweep-dt"),
    ("audit env: infinite --sweep-dt", [*ENV, "--sweep-dt", "inf"], "--sweep-dt"),
    ("audit env: --sweep-dt of 10^10 steps", [*ENV, "--sweep-dt", "1e-9"], "--sweep-dt"),
    ("audit env: --sweep-dt past the horizon", [*ENV, "--sweep-dt", "1e9"], "--sweep-dt"),
    ("audit env: zero --mc-states", [*ENV, "--mc-states", "0"], "--mc-states"),
    ("audit env: negative --mc-states", [*ENV, "--mc-states", "-1"], "--mc-states"),
    ("audit env: --mc-states not a number", [*ENV, "--mc-states", "x"], "--mc-states"),
    ("audit env: zero --mc-dt", [*ENV, "--mc-dt", "0"], "--mc-dt"),
    ("audit env: negative --mc-dt", [*ENV, "--mc-dt", "-0.01"], "--mc-dt"),
    ("audit env: --mc-dt not a number", [*ENV, "--mc-dt", "x"], "--mc-dt"),
    ("audit env: NaN --mc-dt", [*ENV, "--mc-dt", "nan"], "--mc-dt"),
    ("audit env: infinite --mc-dt", [*ENV, "--mc-dt", "inf"], "--mc-dt"),
    ("audit env: --mc-dt of 10^10 steps", [*ENV, "--mc-dt", "1e-9"], "--mc-dt"),
    ("audit env: --mc-dt past the horizon", [*ENV, "--mc-dt", "1e9"], "--mc-dt"),
    ("audit env: zero --mc-repeats", [*ENV, "--mc-repeats", "0"], "--mc-repeats"),
    ("audit env: --mc-repeats not a number", [*ENV, "--mc-repeats", "x"], "--mc-repeats"),
    ("audit env: fractional --mc-repeats", [*ENV, "--mc-repeats", "2.5"], "--mc-repeats"),
    ("audit env: --gradient-repeats of one", [*ENV, "--gradient-repeats", "1"],
     "--gradient-repeats"),
    ("audit env: --gradient-repeats not a number", [*ENV, "--gradient-repeats", "x"],
     "--gradient-repeats"),
    ("audit env: --compare", [*ENV, "--compare", "env.pt"], "no analytic ground truth"),
    ("audit env: --strict", [*ENV, "--strict"], "no analytic ground truth"),
    # figures (of the tiny run; the --baseline cases of a tiny study in ./study)
    ("figures: no inputs", FIG[:1] + FIG[2:], "required"),
    ("figures: a missing input", ["figures", "missing.pt", *FIG[2:]], "missing.pt"),
    ("figures: unknown --baseline", ["figures", "study", *FIG[2:], "--baseline", "nope"],
     "not a variant"),
    ("figures: --baseline without a study", [*FIG, "--baseline", "vip"], "--baseline"),
    ("figures: unknown --ground-truth", [*FIG, "--ground-truth", "magic"], "invalid choice"),
    ("figures: more labels than runs", [*FIG, "--label", "a", "--label", "b"], "--label"),
    ("figures: a label of another algorithm", [*FIG, "--label", "maddpg"], "says maddpg"),
    ("figures: --resolution 1", [*FIG, "--resolution", "1"], "--resolution"),
    ("figures: --resolution not a number", [*FIG, "--resolution", "x"], "--resolution"),
    ("figures: --resolution 10^5", [*FIG, "--resolution", "100000"], "--resolution"),
    ("figures: --processes 0", [*FIG, "--processes", "0"], "--processes"),
    ("figures: --dt-states 0", [*FIG, "--dt-states", "0"], "--dt-states"),
    ("figures: --dt-states 10^9", [*FIG, "--dt-states", "1000000000"], "--dt-states"),
    ("figures: --steps 1", [*FIG, "--steps", "1"], "--steps"),
    ("figures: --steps 10^9", [*FIG, "--steps", "1000000000"], "--steps"),
    ("figures: --seed negative", [*FIG, "--seed", "-1"], "--seed"),
    ("figures: --seed not a number", [*FIG, "--seed", "x"], "--seed"),
    ("figures: zero --dt", [*FIG, "--dt", "0", "0.1"], "--dt"),
    ("figures: negative --dt", [*FIG, "--dt", "-0.1"], "--dt"),
    ("figures: NaN --dt", [*FIG, "--dt", "nan"], "--dt"),
    ("figures: infinite --dt", [*FIG, "--dt", "inf"], "--dt"),
    ("figures: --dt not a number", [*FIG, "--dt", "fast"], "--dt"),
    ("figures: --dims twice one axis", [*FIG, "--dims", "1", "1"], "slice dims"),
    ("figures: --dims out of range", [*FIG, "--dims", "0", "9"], "slice dims"),
    ("figures: --dims of one", [*FIG, "--dims", "0"], "--dims"),
    ("figures: --device", [*FIG, "--device", "tpu9"], "device"),
    ("figures: --threads 0", [*FIG, "--threads", "0"], "--threads"),
    # study (the executor options; the study file's values: tests/test_study.py and the fuzz)
    ("study: missing study file", ["study", "missing.toml", *STUDY[2:]], "missing.toml"),
    ("study: unknown executor", [*STUDY, "--executor", "slurm"], "invalid choice"),
    ("study: --workers 0", [*STUDY, "--workers", "0"], "--workers"),
    ("study: --workers negative", [*STUDY, "--workers", "-2"], "--workers"),
    ("study: --workers not a number", [*STUDY, "--workers", "x"], "--workers"),
    ("study: --scheduler without dask", [*STUDY, "--scheduler", "tcp://127.0.0.1:1"],
     "--scheduler"),
    ("study: unknown budget", [*STUDY, "--budget", "huge"], "invalid choice"),
    ("study: paper budget without paper_steps", [*STUDY, "--budget", "paper"], "paper_steps"),
    ("study: --steps 0", [*STUDY, "--steps", "0"], "--steps"),
    ("study: --steps not a number", [*STUDY, "--steps", "x"], "--steps"),
    ("study: reversed --seeds range", [*STUDY, "--seeds", "3-1"], "3-1"),
    ("study: --seeds of text", [*STUDY, "--seeds", "x"], "integers"),
]

TINY_STUDY = """
task = "oscillator"
steps = 4
seeds = [1]
[task_params]
episode_steps = 5
u_max = 1000.0
[set]
"algo.critic_hidden" = [8]
"algo.batch_size" = 8
"train.probe_states" = 4
[audit]
states = 16
dt_grid = [0.05]
slice_resolution = 3
[variants.vip]
algo = "vip"
"""


@pytest.fixture(scope="module")
def env_run_file(tmp_path_factory) -> bytes:
    """A tiny mpe-spread run (4 steps): what the environment audit cases audit."""
    pytest.importorskip("mpe2")
    from hjbcheck.algorithms.vip import VIPConfig

    out = tmp_path_factory.mktemp("env") / "env.pt"
    config = RunConfig(train=TrainConfig(n_envs=2, log_every=2, checkpoint_every=4,
                                         probe_states=4),
                       algo=VIPConfig(critic_hidden=(8,), model_hidden=(8,), actor_hidden=(8,),
                                      batch_size=8, replay_size=64, observation="local"))
    train(tasks.make("mpe-spread", episode_steps=4), "vip", config, seed=0, steps=4, out=out,
          progress=False)
    return out.read_bytes()


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory, study_cache) -> Path:
    """A finished study of one tiny run: what the figures --baseline cases draw."""
    root = tmp_path_factory.mktemp("study")
    (root / "tiny.toml").write_text(TINY_STUDY)
    with contextlib.redirect_stdout(io.StringIO()):
        records = run_serial(root / "tiny.toml", root / "out")
    assert [r["status"] for r in records] == ["ok"], records
    return root / "out"


@pytest.fixture(scope="module")
def run_file(tmp_path_factory) -> bytes:
    """A tiny real run (3 steps): what the audit cases audit."""
    out = tmp_path_factory.mktemp("run") / "run.pt"
    config = RunConfig(train=TrainConfig(probe_states=4),
                       algo=get_algorithm("vip").make_config({"batch_size": 8,
                                                              "critic_hidden": [8]}))
    train(tasks.make("oscillator"), "vip", config, seed=0, steps=3, out=out, progress=False)
    return out.read_bytes()


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None
            for p in root.rglob("*")}


def _alarm(signum, frame):
    raise TimeoutError("no answer after 120 s: a bad value let the work start")


@pytest.mark.parametrize("case, argv, words", CASES, ids=[c[0] for c in CASES])
def test_bad_value_is_one_line_exit_2_nothing_written(case, argv, words, run_file, tmp_path,
                                                      monkeypatch, request):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run.pt").write_bytes(run_file)
    (tmp_path / "bad.toml").write_text("[algo\nlr = \n")
    (tmp_path / "s.toml").write_text(TINY_STUDY)
    if "env.pt" in argv:
        (tmp_path / "env.pt").write_bytes(request.getfixturevalue("env_run_file"))
    if "study" in argv[1:2]:
        shutil.copytree(request.getfixturevalue("study_dir"), tmp_path / "study")
    before = _snapshot(tmp_path)
    err = io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(120)  # a guard against a case that starts the work, not a speed limit
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                status = cli.main(argv)
            except SystemExit as exc:  # argparse's errors
                status = exc.code
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    lines = err.getvalue().splitlines()
    command = argv[0]
    assert status == 2, (status, lines)
    assert len(lines) == 1 and lines[0].startswith(f"hjbcheck {command}: error: "), lines
    assert words in lines[0], lines
    assert _snapshot(tmp_path) == before, "something was written"
