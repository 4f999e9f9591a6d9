"""Every command refuses an --out it cannot write: one line, exit status 2, before any work.

Commands x bad paths, one table. The run files given do not exist, so a command that loaded
anything before checking --out would fail with another message; the work itself (training,
ground truth, the audit) is replaced by a function that fails the test if it is called.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hjbcheck import cli

ROOT = Path(__file__).resolve().parents[1]
FIGS = ROOT / "paper_figs"

# command -> (argv builder given --out, the kind of path it writes)
COMMANDS = {
    "train": (lambda out: ["train", "oscillator", "--algo", "vip", "--steps", "1", "--out", out],
              "file"),
    "groundtruth": (lambda out: ["groundtruth", "oscillator", "--states", "3", "--out", out],
                    "file"),
    "audit": (lambda out: ["audit", "missing-run.pt", "--out", out], "dir"),
    "figures": (lambda out: ["figures", "missing-run.pt", "--out", out], "dir"),
    "fig_value_contours": (lambda out: ["--vip", "a.pt", "--novgi", "b.pt", "--out", out], "file"),
    "fig_gradient_surface": (lambda out: ["--vip", "a.pt", "--novgi", "b.pt", "--out", out],
                             "file"),
    "fig_dt_sensitivity": (lambda out: ["--vip", "a.pt", "--maddpg", "b.pt", "--out", out],
                           "file"),
}


def run_command(name: str, argv: list[str]) -> int:
    """The command's exit status, in this process."""
    if name.startswith("fig_"):
        sys.path.insert(0, str(FIGS))
        try:
            import importlib

            module = importlib.import_module(name)
            return module.run_main(module.main, argv)
        finally:
            sys.path.remove(str(FIGS))
    return cli.main(argv)


def bad_paths(root: Path, kind: str) -> dict:
    """{case: (--out, words the message must contain)}."""
    blocker = root / "blocker"
    blocker.write_text("a regular file")
    (root / "existing").mkdir()
    cases = {"parent is a file": (blocker / "sub" / ("out" if kind == "dir" else "out.png"),
                                  "is a file, so the directory")}
    if kind == "file":
        cases["a directory, not a file"] = (root / "existing", "is a directory")
    else:
        cases["a file, not a directory"] = (blocker, "is a file, not a directory")
    return cases


@pytest.fixture(autouse=True)
def no_work(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("the command started its work before checking --out")

    import hjbcheck.commands.audit
    import hjbcheck.commands.groundtruth
    import hjbcheck.commands.train

    # Where each command looks the name up (its own module), so that the stand-in is called.
    monkeypatch.setattr(hjbcheck.commands.train, "train", fail)
    monkeypatch.setattr(hjbcheck.commands.groundtruth, "compute", fail)
    monkeypatch.setattr(hjbcheck.commands.audit, "audit_critic", fail)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_bad_out_is_one_line_exit_2_and_nothing_written(name, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    build, kind = COMMANDS[name]
    for case, (out, words) in bad_paths(tmp_path, kind).items():
        before = sorted(str(p) for p in tmp_path.rglob("*"))
        assert run_command(name, build(str(out))) == 2, case
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (case, err)
        assert "--out" in err and words in err, (case, err)
        assert sorted(str(p) for p in tmp_path.rglob("*")) == before, case


# "No permission" needs a process that lacks it. As root (this machine's test runs) the check
# runs in a child without the capabilities that let root write anywhere (CAP_DAC_OVERRIDE and
# CAP_DAC_READ_SEARCH, dropped by setpriv from the bounding set), so that a mode 0555 directory
# is read-only to it as to any user; otherwise in a child of the same user.
_CHILD = """
import json, sys
sys.path.insert(0, sys.argv[1])
import test_bad_paths as t
out = sys.argv[2]
results = {}
for name, (build, kind) in t.COMMANDS.items():
    target = out if kind == "dir" else out + "/out.png"
    import io, contextlib
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = t.run_command(name, build(target))
    results[name] = [status, err.getvalue()]
print(json.dumps(results))
"""


@pytest.mark.skipif(os.geteuid() == 0 and shutil.which("setpriv") is None,
                    reason="as root, needs setpriv to drop CAP_DAC_OVERRIDE")
def test_out_without_write_permission(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    drop = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"] \
        if os.geteuid() == 0 else []
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "HOME": str(tmp_path),
           "MPLCONFIGDIR": str(tmp_path / "mpl")}
    try:
        child = subprocess.run([*drop, sys.executable, "-c", _CHILD, str(Path(__file__).parent),
                                str(locked / "sub")], capture_output=True, text=True, env=env,
                               cwd=tmp_path, check=False)
    finally:
        locked.chmod(0o755)
    assert child.returncode == 0, child.stderr
    results = json.loads(child.stdout.strip().splitlines()[-1])
    assert set(results) == set(COMMANDS)
    for name, (status, err) in results.items():
        assert status == 2, (name, err)
        assert len(err.strip().splitlines()) == 1 and f"cannot write in {locked}" in err, (name, err)
    assert list(locked.iterdir()) == []
