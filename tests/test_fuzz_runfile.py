"""Hostile and broken run files end in the one clear error, and never run foreign code.

A real run.pt (a tiny training run, made once per module) is mutated byte by byte, truncated,
spliced into itself, and rebuilt with a random entry of its dict replaced; handcrafted files
carry pickles that would run code, import a module or allocate a tensor of 10^12 elements.
Every case ends in one of two ways: `load_run` returns a Run (a mutation that only changed
weights) or raises UserError with one line; through `hjbcheck audit` the command exits 2 with
one line on stderr and writes nothing, or gets as far as the audit itself (which is replaced by
a sentinel). No case may raise anything else, hang (each case runs under an alarm: a guard
against a hang, not a speed limit) or create the payloads' marker file.
"""

from __future__ import annotations

import collections
import contextlib
import io
import os
import pickle
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hjbcheck import cli, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import FORMAT, Run, load_run, read_run_file

ROOT = Path(__file__).resolve().parents[1]
HANG_GUARD_S = 120  # per case; a case that takes this long is a hang
EXAMPLES = 50  # per property in the default suite; the slow versions try 10x as many
FUZZ = settings(max_examples=EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FUZZ_SLOW = settings(FUZZ, max_examples=10 * EXAMPLES)
# The module whose import would create the marker (handcrafted "import a module" payloads).
EVIL_MODULE = "hjbcheck_fuzz_payload"


class Hang(Exception):
    """A case ran past HANG_GUARD_S."""


@contextlib.contextmanager
def hang_guard(seconds: int = HANG_GUARD_S):
    def fire(signum, frame):
        raise Hang(f"no result after {seconds} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture(scope="module")
def marker(tmp_path_factory) -> Path:
    """The file every payload would create; payload modules live beside it."""
    root = tmp_path_factory.mktemp("payload")
    path = root / "MARKER"
    (root / f"{EVIL_MODULE}.py").write_text(
        f"open({str(path)!r}, 'w').write('imported')\nclass Payload:\n    pass\n")
    sys.path.insert(0, str(root))
    yield path
    sys.path.remove(str(root))
    sys.modules.pop(EVIL_MODULE, None)


def _zip_regions(data: bytes) -> list[tuple[int, int]]:
    """Byte ranges of a torch zip worth aiming at: the pickle, every local header, the central
    directory (a uniform position would nearly always land in tensor data)."""
    regions = []
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        infos = z.infolist()
        for info in infos:
            start = info.header_offset
            regions.append((start, start + 30 + len(info.filename) + 64))
            if info.filename.endswith("data.pkl"):
                regions.append((start, start + 100 + info.compress_size))
        end = max(i.header_offset + 30 + len(i.filename) + i.compress_size for i in infos)
    regions.append((end, len(data)))
    return [(a, min(b, len(data))) for a, b in regions]


def check_load(path: Path) -> Run | str:
    """The Run, or the one-line message of the UserError; anything else fails the test."""
    with hang_guard():
        try:
            return load_run(path)
        except UserError as exc:
            message = str(exc)
    assert message and "\n" not in message, repr(message)
    return message


class Reached(Exception):
    """The audit command loaded every file and got to the audit itself."""


def check_audit(path: Path, out: Path) -> None:
    """`hjbcheck audit PATH` in this process: exit 2 with one line and nothing written, or the
    audit reached (the file loaded)."""
    def reached(*args, **kwargs):
        raise Reached

    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, hang_guard(), contextlib.redirect_stderr(err):
        import hjbcheck.commands.audit

        mp.setattr(hjbcheck.commands.audit, "audit_critic", reached)
        try:
            status = cli.main(["audit", str(path), "--out", str(out), "--no-cache"])
        except Reached:
            return
    lines = err.getvalue().splitlines()
    assert status == 2, (status, err.getvalue())
    assert len(lines) == 1 and lines[0].startswith("hjbcheck audit: error: "), lines
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# Byte-level fuzz: mutations, truncations, splices
# --------------------------------------------------------------------------------------------


def _mutated(real: bytes, data) -> bytes:
    """`real` with 1-8 bytes changed, aimed at a zip structure three times in four."""
    regions = _zip_regions(real)
    out = bytearray(real)
    for _ in range(data.draw(st.integers(1, 8), label="mutations")):
        if data.draw(st.integers(0, 3)) == 0:
            lo, hi = 0, len(real)
        else:
            lo, hi = data.draw(st.sampled_from(regions))
        pos = data.draw(st.integers(lo, max(lo, hi - 1)))
        out[pos] = data.draw(st.integers(0, 255).filter(lambda b, p=pos: b != real[p]))
    return bytes(out)


def _spliced(real: bytes, data) -> bytes:
    """`real` with a range replaced by another range of itself (or cut out)."""
    n = len(real)
    a = data.draw(st.integers(0, n - 1))
    b = data.draw(st.integers(a, n))
    c = data.draw(st.integers(0, n - 1))
    d = data.draw(st.integers(c, min(n, c + 4096)))
    return real[:a] + real[c:d] + real[b:]


def _fuzz_load(real, data, tmp_path_factory, make):
    path = tmp_path_factory.mktemp("fuzz") / "run.pt"
    path.write_bytes(make(real, data))
    check_load(path)


@FUZZ
@given(data=st.data())
def test_mutated_run_file(real_run, data, tmp_path_factory):
    _fuzz_load(real_run, data, tmp_path_factory, _mutated)


@FUZZ
@given(data=st.data())
def test_truncated_run_file(real_run, data, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "run.pt"
    path.write_bytes(real_run[: data.draw(st.integers(0, len(real_run) - 1))])
    assert isinstance(check_load(path), str)  # a zip without its end is never a run


@FUZZ
@given(data=st.data())
def test_spliced_run_file(real_run, data, tmp_path_factory):
    _fuzz_load(real_run, data, tmp_path_factory, _spliced)


@pytest.mark.slow
@FUZZ_SLOW
@given(data=st.data())
def test_mutated_and_spliced_run_file_long(real_run, data, tmp_path_factory):
    make = _mutated if data.draw(st.booleans()) else _spliced
    _fuzz_load(real_run, data, tmp_path_factory, make)


@FUZZ
@given(data=st.data())
def test_audit_of_a_mutated_run_file(real_run, data, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    path = root / "run.pt"
    make = data.draw(st.sampled_from([_mutated, _spliced]))
    path.write_bytes(make(real_run, data))
    check_audit(path, root / "audit")


# --------------------------------------------------------------------------------------------
# Structural fuzz: a valid torch file with one entry of the run dict replaced
# --------------------------------------------------------------------------------------------


def _leaves(obj, prefix=()):
    """Every (path, value) of the nested dicts and lists, containers included."""
    yield prefix, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*prefix, k))
    elif isinstance(obj, list) and obj:
        yield from _leaves(obj[0], (*prefix, 0))


def _shared_bomb(depth: int):
    """A list nested `depth` deep whose every level holds the level below twice: a few bytes
    pickled, 2^depth elements to anything that walks or prints it."""
    node: list = [0]
    for _ in range(depth):
        node = [node, node]
    return node


HOSTILE_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
    st.text(max_size=20), st.binary(max_size=20), st.just(float("inf")),
    st.lists(st.integers(-3, 3), max_size=4), st.dictionaries(st.text(max_size=5),
                                                               st.integers(), max_size=3),
    st.sampled_from([torch.zeros(0), torch.full((3,), float("nan")), torch.zeros(2, 2, 2),
                     torch.zeros(1).expand(10**12), torch.zeros(3, dtype=torch.int64),
                     torch.zeros(2, dtype=torch.complex64)]),
    st.integers(20, 60).map(_shared_bomb),
)


def _with(obj, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: _with(obj[head], rest, value)}
    return [_with(obj[0], rest, value), *obj[1:]]


@pytest.fixture(scope="module")
def real_dict(real_run, tmp_path_factory) -> dict:
    path = tmp_path_factory.mktemp("dict") / "run.pt"
    path.write_bytes(real_run)
    return read_run_file(path)


def _structure_case(real_dict, data, root: Path) -> Path:
    paths = [p for p, _ in _leaves(real_dict)]
    target = data.draw(st.sampled_from(paths), label="entry")
    if target and data.draw(st.integers(0, 4)) == 0:  # or remove it
        parent = _leaves_get(real_dict, target[:-1])
        value = {k: v for k, v in parent.items() if k != target[-1]} \
            if isinstance(parent, dict) else []
        new = _with(real_dict, target[:-1], value)
    else:
        new = _with(real_dict, target, data.draw(HOSTILE_VALUES, label="value"))
    path = root / "run.pt"
    torch.save(new, path)
    return path


def _leaves_get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


@FUZZ
@given(data=st.data())
def test_run_file_with_a_replaced_entry(real_dict, data, tmp_path_factory):
    check_load(_structure_case(real_dict, data, tmp_path_factory.mktemp("struct")))


@FUZZ
@given(data=st.data())
def test_audit_of_a_run_file_with_a_replaced_entry(real_dict, data, tmp_path_factory):
    root = tmp_path_factory.mktemp("struct")
    check_audit(_structure_case(real_dict, data, root), root / "audit")


@pytest.mark.slow
@FUZZ_SLOW
@given(data=st.data())
def test_run_file_with_a_replaced_entry_long(real_dict, data, tmp_path_factory):
    check_load(_structure_case(real_dict, data, tmp_path_factory.mktemp("struct")))


# --------------------------------------------------------------------------------------------
# Handcrafted hostile files
# --------------------------------------------------------------------------------------------


class _Call:
    """Pickles as a call of `func(*args)`: what a hostile file's __reduce__ does."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


class _Storage:
    pass


class _Tensor:
    """Pickles as torch's tensor rebuild over storage record "0" (size and stride as given)."""

    def __init__(self, size, stride):
        self.size, self.stride = size, stride

    def __reduce__(self):
        return (torch._utils._rebuild_tensor_v2,
                (_Storage(), 0, self.size, self.stride, False, collections.OrderedDict()))


def _pickle(obj, storage_numel: int = 4) -> bytes:
    class Pickler(pickle.Pickler):
        def persistent_id(self, o):
            if isinstance(o, _Storage):
                return ("storage", torch.FloatStorage, "0", "cpu", storage_numel)
            return None

    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


def _torch_zip(real: bytes, data_pkl: bytes) -> bytes:
    """A torch zip with the records of a 4-float tensor and `data_pkl` as its pickle."""
    buf = io.BytesIO()
    torch.save(torch.zeros(4), buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for info in src.infolist():
            z.writestr(info.filename,
                       data_pkl if info.filename.endswith("data.pkl") else src.read(info))
    return out.getvalue()


def hostile_files(real: bytes, marker: Path) -> dict[str, bytes]:
    """{case: file bytes}. Each payload, if it ran, would create `marker`."""
    touch = _Call(os.system, f"touch {marker}")
    write = _Call(open, str(marker), "w")
    exec_ = _Call(exec, f"open({str(marker)!r}, 'w')")
    run = {"format": FORMAT}
    saved = io.BytesIO()
    torch.save({**run, "payload": write}, saved)  # torch's own writer, with the payload inside
    import_payload = pickle.dumps({**run, "x": _Call(__import__, EVIL_MODULE)}, protocol=2)
    # GLOBAL hjbcheck_fuzz_payload Payload: unpickling would import the module.
    by_name = (b"\x80\x02}q\x00X\x06\x00\x00\x00formatq\x01X\x0e\x00\x00\x00" + FORMAT.encode()
               + b"q\x02sc" + EVIL_MODULE.encode() + b"\nPayload\nq\x03.")
    return {
        "raw pickle: os.system": pickle.dumps(touch, protocol=2),
        "raw pickle: exec": pickle.dumps(exec_, protocol=4),
        "raw pickle: import by name": by_name,
        "torch zip: os.system": _torch_zip(real, pickle.dumps({**run, "x": touch}, protocol=2)),
        "torch zip: open": saved.getvalue(),
        "torch zip: __import__": _torch_zip(real, import_payload),
        "torch zip: import by name": _torch_zip(real, by_name),
        "torch zip: storage of 10^12 floats": _torch_zip(
            real, _pickle({**run, "w": _Tensor((10**12,), (1,))}, storage_numel=10**12)),
        "torch zip: tensor of 10^12 floats on 4": _torch_zip(
            real, _pickle({**run, "w": _Tensor((10**12,), (1,))})),
        "torch zip: 10^6 x 10^6 tensor on 4": _torch_zip(
            real, _pickle({**run, "w": _Tensor((10**6, 10**6), (10**6, 1))})),
        "empty file": b"",
        "zip of nothing": _empty_zip(),
        "not a zip": b"PK\x03\x04" + b"\0" * 100,
        "text": b"format = 'hjbcheck.run/1'\n",
        "deep nesting": _torch_zip(real, b"\x80\x02" + b"]" * 20000 + b"a" * 19999 + b"."),
    }


def _empty_zip() -> bytes:
    out = io.BytesIO()
    zipfile.ZipFile(out, "w").close()
    return out.getvalue()


def test_hostile_files_are_refused_and_run_nothing(real_run, marker, tmp_path):
    cases = hostile_files(real_run, marker)
    for case, content in cases.items():
        path = tmp_path / f"{len(list(tmp_path.iterdir()))}.pt"
        path.write_bytes(content)
        outcome = check_load(path)
        assert isinstance(outcome, str), case
        check_audit(path, tmp_path / "audit")
        assert not marker.exists(), case
    assert EVIL_MODULE not in sys.modules


def test_hostile_files_through_the_command_line(real_run, marker, tmp_path):
    """Two real `hjbcheck audit` processes (side by side) on payload files: exit 2, one line,
    no marker; the payload module is importable in them, so only refusal keeps it out."""
    cases = hostile_files(real_run, marker)
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
           "PYTHONPATH": os.pathsep.join([str(ROOT), str(marker.parent)])}
    procs = {}
    for case in ("torch zip: os.system", "torch zip: import by name"):
        path = tmp_path / f"{len(procs)}.pt"
        path.write_bytes(cases[case])
        procs[case] = subprocess.Popen(
            [sys.executable, "-m", "hjbcheck.cli", "audit", str(path), "--out",
             str(tmp_path / f"audit{len(procs)}")], cwd=tmp_path, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for case, proc in procs.items():
        _, stderr = proc.communicate(timeout=HANG_GUARD_S * 3)
        assert proc.returncode == 2, (case, stderr)
        assert len(stderr.splitlines()) == 1 and "refused" in stderr, (case, stderr)
    assert not marker.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.pt", "1.pt"]


# --------------------------------------------------------------------------------------------
# Ground-truth cache entries read back: a corrupt entry is recomputed, never trusted
# --------------------------------------------------------------------------------------------

CACHE_SETTINGS = {"states": 16, "points_per_trajectory": 4, "slice_resolution": 3,
                  "dt_grid": (0.05,), "fixed_point_trajectories": 1, "fixed_point_points": 2}


@pytest.fixture(scope="module")
def cache_entry(tmp_path_factory):
    """(task, settings, cache dir, key, the entry's .npz and .json bytes, its arrays)."""
    from hjbcheck.audit import cache
    from hjbcheck.audit.reference import ReferenceSettings, build_reference

    task = tasks.make("oscillator", u_max=None)  # LQR everywhere: cheap to recompute
    settings = ReferenceSettings(**CACHE_SETTINGS)
    root = tmp_path_factory.mktemp("cache")
    key = build_reference(task, settings, cache_dir=root).meta["cache"]["key"]
    npz, meta = (root / "audit-reference" / f"{key}{s}" for s in (".npz", ".json"))
    arrays, _ = cache.load(root, key)
    return task, settings, root, key, npz.read_bytes(), meta.read_bytes(), arrays


def _same_arrays(a: dict, b: dict) -> bool:
    import numpy as np

    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@FUZZ
@given(data=st.data())
def test_corrupt_cache_entry_is_never_trusted(cache_entry, data, tmp_path_factory):
    from hjbcheck.audit import cache

    _, _, _, key, npz, meta, arrays = cache_entry
    root = tmp_path_factory.mktemp("cache")
    files = {".npz": npz, ".json": meta}
    which = data.draw(st.sampled_from(sorted(files)))
    content = bytearray(files[which])
    if data.draw(st.booleans()):
        del content[data.draw(st.integers(0, len(content) - 1)):]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            content[data.draw(st.integers(0, len(content) - 1))] = data.draw(st.integers(0, 255))
    files[which] = bytes(content)
    (root / "audit-reference").mkdir()
    for suffix, body in files.items():
        (root / "audit-reference" / f"{key}{suffix}").write_bytes(body)
    with hang_guard():
        entry = cache.load(root, key)
    # Unreadable or changed: None (recomputed); else exactly what was written.
    assert entry is None or _same_arrays(entry[0], arrays)


def test_corrupt_cache_entries_are_recomputed(cache_entry, tmp_path):
    """build_reference on a damaged entry: a miss, recomputed to the same numbers, rewritten."""
    import json

    import numpy as np

    from hjbcheck.audit.reference import build_reference

    task, settings, _, key, npz, meta, arrays = cache_entry
    other = io.BytesIO()
    np.savez_compressed(other, **{k: np.zeros_like(v) for k, v in arrays.items()})
    edited = json.loads(meta)
    edited["episode_time"] = 2 * edited["episode_time"]
    damages = {
        "truncated arrays": (npz[: len(npz) // 2], meta),
        "other valid arrays under the key": (other.getvalue(), meta),
        "an edited number in the .json": (npz, json.dumps(edited).encode()),
        "a .json that is a list": (npz, b"[1, 2]"),
        "an empty .json": (npz, b""),
    }
    for case, (npz_bytes, meta_bytes) in damages.items():
        root = tmp_path / str(len(list(tmp_path.iterdir())))
        (root / "audit-reference").mkdir(parents=True)
        (root / "audit-reference" / f"{key}.npz").write_bytes(npz_bytes)
        (root / "audit-reference" / f"{key}.json").write_bytes(meta_bytes)
        ref = build_reference(task, settings, cache_dir=root)
        assert ref.meta["cache"]["status"] == "miss", case
        assert ref.meta["episode_time"] == json.loads(meta)["episode_time"], case
        assert (root / "audit-reference" / f"{key}.npz").read_bytes() == npz, case
        assert build_reference(task, settings, cache_dir=root).meta["cache"]["status"] == "hit"


# --------------------------------------------------------------------------------------------
# audit.json read back (paper_figs/fig_dt_sensitivity plots the dt sweeps of two audits)
# --------------------------------------------------------------------------------------------


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                max_size=3),
    max_leaves=6,
)


def check_dt_figure(path: Path, other: Path, out: Path) -> None:
    """fig_dt_sensitivity on two audit.json files: exit 2 with one line, or the figure drawn
    (the drawing replaced by a sentinel)."""
    sys.path.insert(0, str(ROOT / "paper_figs"))
    try:
        import fig_dt_sensitivity as fig
        from _common import run_main
    finally:
        sys.path.remove(str(ROOT / "paper_figs"))

    def reached(*args, **kwargs):
        raise Reached

    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, hang_guard(), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        mp.setattr(fig.audit_figures, "dt_sweep_figure", reached)
        try:
            status = run_main(fig.main, ["--vip", str(path), "--maddpg", str(other), "--out",
                                         str(out)])
        except Reached:
            return
    lines = err.getvalue().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error: "), (status, lines)
    assert not out.exists()


@FUZZ
@given(data=st.data())
def test_broken_audit_json_read_back(real_audit, data, tmp_path_factory):
    import json

    root = tmp_path_factory.mktemp("json")
    audit = json.loads(real_audit)
    if data.draw(st.booleans()):
        paths = [p for p, _ in _leaves(audit)]
        read = [p for p in paths if p[:1] == ("dt_sweep",)]  # what the figure reads
        target = data.draw(st.sampled_from(read if data.draw(st.booleans()) else paths),
                           label="entry")
        body = json.dumps(_with(audit, target, data.draw(JSON_VALUES, label="value"))).encode()
    else:
        content = bytearray(real_audit)
        for _ in range(data.draw(st.integers(1, 4))):
            content[data.draw(st.integers(0, len(content) - 1))] = data.draw(st.integers(0, 255))
        body = bytes(content)
    (root / "a.json").write_bytes(body)
    (root / "b.json").write_bytes(real_audit)
    order = data.draw(st.booleans())
    first, second = (root / "a.json", root / "b.json")[:: 1 if order else -1]
    check_dt_figure(first, second, root / "fig.png")


# --------------------------------------------------------------------------------------------
# --resume of a run file whose training state is damaged
# --------------------------------------------------------------------------------------------


def _resume_outcome(path: Path) -> str | None:
    """Resume the tiny run for 2 more steps: None if it trains, else the one-line message."""
    algo = get_algorithm("vip").make_config({"batch_size": 8, "replay_size": 128,
                                             "critic_hidden": [8], "model_hidden": [8],
                                             "actor_hidden": [8]})
    config = RunConfig(train=TrainConfig(probe_states=4, log_every=4, checkpoint_every=6,
                                         n_envs=2), algo=algo)
    with hang_guard():
        try:
            train(tasks.make("oscillator"), "vip", config, seed=1, steps=14, out=path,
                  resume=True, progress=False)
            return None
        except UserError as exc:
            message = str(exc)
    assert message and "\n" not in message, repr(message)
    return message


def _resume_case(real_dict, data, root: Path) -> Path:
    paths = [p for p, _ in _leaves(real_dict) if p[:1] == ("resume",) and len(p) > 1]
    target = data.draw(st.sampled_from(paths), label="entry")
    path = root / "run.pt"
    torch.save(_with(real_dict, target, data.draw(HOSTILE_VALUES, label="value")), path)
    return path


@settings(FUZZ, max_examples=15)
@given(data=st.data())
def test_resume_of_a_damaged_training_state(real_dict, data, tmp_path_factory):
    _resume_outcome(_resume_case(real_dict, data, tmp_path_factory.mktemp("resume")))


@pytest.mark.slow
@FUZZ_SLOW
@given(data=st.data())
def test_resume_of_a_damaged_training_state_long(real_dict, data, tmp_path_factory):
    _resume_outcome(_resume_case(real_dict, data, tmp_path_factory.mktemp("resume")))


# --------------------------------------------------------------------------------------------
# Study files (hjbcheck study FILE --list: read, checked and expanded, nothing run or written)
# --------------------------------------------------------------------------------------------

TOML_VALUES = ["-1", "0", "[]", "{}", "'x'", "1e400", "nan", "-inf", "true", "[[1]]",
               "'../../../../etc/passwd'", "99999999999999999999", "[1, 'a']", "{ a = 1 }",
               "'vip'", "1.5", "''", "[0.1, 0.01]"]


@pytest.fixture(scope="module")
def studies(tmp_path_factory) -> Path:
    """A copy of studies/ (the study files name their configs relative to themselves)."""
    import shutil

    root = tmp_path_factory.mktemp("studies") / "studies"
    shutil.copytree(ROOT / "studies", root)
    return root


def check_study(path: Path, out: Path) -> None:
    err = io.StringIO()
    with hang_guard(), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            status = cli.main(["study", str(path), "--out", str(out), "--list"])
        except SystemExit as exc:
            status = exc.code
    lines = err.getvalue().splitlines()
    assert status in (0, 2), (status, lines)
    if status == 2:
        assert len(lines) == 1 and lines[0].startswith("hjbcheck study: error: "), lines
    assert not out.exists()


@FUZZ
@given(data=st.data())
def test_broken_study_file(studies, data, tmp_path_factory):
    _study_case(studies, data, tmp_path_factory)


@pytest.mark.slow
@FUZZ_SLOW
@given(data=st.data())
def test_broken_study_file_long(studies, data, tmp_path_factory):
    _study_case(studies, data, tmp_path_factory)


def _study_case(studies, data, tmp_path_factory):
    """A study file with a value replaced by a hostile one, a line dropped or bytes changed."""
    files = sorted(p for p in studies.glob("*.toml"))
    source = data.draw(st.sampled_from(files), label="study")
    lines = source.read_text().splitlines()
    how = data.draw(st.sampled_from(["value", "bytes", "drop line"]))
    if how == "value":
        assignments = [i for i, line in enumerate(lines)
                       if "=" in line and not line.lstrip().startswith("#")]
        i = data.draw(st.sampled_from(assignments))
        key = lines[i].split("=", 1)[0]
        lines[i] = f"{key}= {data.draw(st.sampled_from(TOML_VALUES), label='value')}"
        text = "\n".join(lines).encode()
    elif how == "drop line":
        del lines[data.draw(st.integers(0, len(lines) - 1))]
        text = "\n".join(lines).encode()
    else:
        content = bytearray(source.read_bytes())
        for _ in range(data.draw(st.integers(1, 4))):
            content[data.draw(st.integers(0, len(content) - 1))] = data.draw(st.integers(0, 255))
        text = bytes(content)
    path = studies / f"fuzz-{source.name}"
    path.write_bytes(text)
    try:
        check_study(path, tmp_path_factory.mktemp("study") / "out")
    finally:
        path.unlink()
