"""Concurrent writers: processes writing the same ground-truth cache entry, or training into
the same run file, at the same time neither corrupt it nor lose a result.

- Cache: two processes rewrite one entry hundreds of times with their own arrays while this
  process reads it; every entry read is one writer's arrays with that writer's .json (never a
  mix: the digest ties them), and each writer's own entry is there at the end.
- Training: two `hjbcheck train` into one --out at once: one trains, the other refuses in one
  line (exit 2); the run file and its CSV are the winner's. Two resumes of one run likewise
  (slow).
- Slow: two `hjbcheck audit` processes computing one cache entry at once both finish with the
  same numbers, and the entry is readable after.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hjbcheck.audit import cache
from hjbcheck.training.runfile import load_run

ROOT = Path(__file__).resolve().parents[1]
ENV = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1",
       "OMP_NUM_THREADS": "1"}
WRITES = 300

_WRITER = """
import sys
import numpy as np
from hjbcheck.audit import cache
root, who, writes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
print("ready", flush=True)
sys.stdin.readline()  # start together
for i in range(writes):
    arrays = {"who": np.full(1000, who), "i": np.array(i)}
    cache.save(root, "shared", arrays, {"who": who, "i": i})
cache.save(root, f"own-{who}", {"who": np.full(3, who)}, {"who": who})
"""


def test_two_processes_writing_one_cache_entry(tmp_path):
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path), str(who),
                               str(WRITES)], env={**ENV, "HOME": str(tmp_path)},
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for who in (1, 2)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    reads = {"none": 0, 1: 0, 2: 0}
    while any(p.poll() is None for p in procs):
        entry = cache.load(tmp_path, "shared")
        if entry is None:
            reads["none"] += 1
            continue
        arrays, meta = entry
        who = meta["who"]
        assert np.array_equal(arrays["who"], np.full(1000, who)), "arrays of one writer, " \
                                                                   "json of the other"
        assert int(arrays["i"]) == meta["i"]
        reads[who] += 1
    assert [p.wait() for p in procs] == [0, 0]
    final = cache.load(tmp_path, "shared")
    assert final is not None and final[1]["i"] == WRITES - 1
    for who in (1, 2):
        own = cache.load(tmp_path, f"own-{who}")
        assert own is not None and own[1]["who"] == who
    assert reads[1] + reads[2] > 0, reads  # the reader saw entries while they were rewritten


def _train_argv(out: Path, seed: int, steps: int = 12, *extra: str) -> list[str]:
    argv = [sys.executable, "-m", "hjbcheck.cli", "train", "oscillator", "--algo", "vip",
            "--seed", str(seed), "--steps", str(steps), "--out", str(out), "--quiet"]
    for kv in ("algo.batch_size=16", "algo.critic_hidden=[8]", "algo.model_hidden=[8]",
               "algo.actor_hidden=[8]", "train.probe_states=4", "train.log_every=1",
               "train.checkpoint_every=1"):
        argv += ["--set", kv]
    return argv + list(extra)


def _race(argvs: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess]:
    procs = [subprocess.Popen(a, cwd=cwd, env={**ENV, "HOME": str(cwd)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for a in argvs]
    outputs = [p.communicate() for p in procs]
    return [subprocess.CompletedProcess(p.args, p.returncode, *o) for p, o in zip(procs, outputs)]


def _one_refused(done: list[subprocess.CompletedProcess]) -> int:
    """The index of the process that trained; the other refused in one line."""
    statuses = sorted(d.returncode for d in done)
    assert statuses == [0, 2], [(d.returncode, d.stderr) for d in done]
    loser = next(d for d in done if d.returncode == 2)
    lines = loser.stderr.strip().splitlines()
    assert len(lines) == 1 and ("another process is training into" in lines[0]
                                or "exists; pass --resume" in lines[0]), lines
    return next(i for i, d in enumerate(done) if d.returncode == 0)


def test_two_trainings_into_one_run_file(tmp_path):
    out = tmp_path / "run.pt"
    done = _race([_train_argv(out, 1), _train_argv(out, 2)], tmp_path)
    winner = _one_refused(done)
    run = load_run(out)
    assert run.seed == (1, 2)[winner] and run.steps == 12
    rows = out.with_suffix(".csv").read_text().splitlines()
    assert len(rows) == 1 + len(run.curves["step"])
    assert [float(r.split(",")[0]) for r in rows[1:]] == run.curves["step"]
    # Nothing else is left: no lock file, no temporary file (.cache, .config: HOME is here).
    assert sorted(p.name for p in tmp_path.iterdir() if p.name not in (".cache", ".config")) == \
        ["run.csv", "run.png", "run.pt"]


@pytest.mark.slow
def test_two_resumes_of_one_run(tmp_path):
    out = tmp_path / "run.pt"
    first = subprocess.run(_train_argv(out, 1, 6), cwd=tmp_path, env={**ENV, "HOME": str(tmp_path)},
                           capture_output=True, text=True, check=False)
    assert first.returncode == 0, first.stderr
    done = _race([_train_argv(out, 1, 12, "--resume"), _train_argv(out, 1, 18, "--resume")],
                 tmp_path)
    winner = _one_refused(done)
    assert load_run(out).steps == (12, 18)[winner]


@pytest.mark.slow
def test_two_audits_computing_one_cache_entry(tmp_path):
    out = tmp_path / "run.pt"
    subprocess.run(_train_argv(out, 3, 4), cwd=tmp_path, env={**ENV, "HOME": str(tmp_path)},
                   check=True, capture_output=True)
    audit = [sys.executable, "-m", "hjbcheck.cli", "audit", str(out), "--states", "32",
             "--slice-resolution", "5", "--cache-dir", str(tmp_path / "cache")]
    done = _race([[*audit, "--out", str(tmp_path / "a")], [*audit, "--out", str(tmp_path / "b")]],
                 tmp_path)
    assert [d.returncode for d in done] == [0, 0], [d.stderr for d in done]
    a, b = (json.loads((tmp_path / d / "audit.json").read_text()) for d in "ab")
    for section in ("value", "gradient", "policy", "ground_truth", "dt_sweep"):
        a[section].pop("uncached_cost_s", None)
        b[section].pop("uncached_cost_s", None)
        assert a[section] == b[section], section
    entries = list((tmp_path / "cache" / "audit-reference").glob("*.json"))
    assert len(entries) == 1
    assert cache.load(tmp_path / "cache", entries[0].stem) is not None
