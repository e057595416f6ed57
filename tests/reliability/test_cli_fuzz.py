"""The command line never answers with a traceback. Hypothesis draws argument values and file contents
for the subcommands (run --check, eval, track, replay, calibrate); whatever it draws, `needle` either
works (exit 0 or 1) or prints one error line and exits 2. The inputs found by hand that used to give
a traceback, hang or silently pass are pinned below as examples (PINNED). Every example is bounded
(ncc tracker, tiny datasets, `run --check`), so the whole file runs in tens of seconds."""
import os
import shutil
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from needle.cli import main as cli_main

from matrix import BASE

FUZZ = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SCENARIO = BASE.split("[[injections]]")[0].format(name="fuzz", tracker="simulated", duration=2.0,
                                                  transport="direct", extra="")


# ------------------------------------------------------------------ a workspace every example starts from
def _sequence(folder: Path, frames: int = 4) -> None:
    folder.mkdir(parents=True)
    for k in range(1, frames + 1):
        image = ((np.arange(32 * 48).reshape(32, 48) * (k + 3)) % 251).astype(np.uint8)
        cv2.imwrite(str(folder / f"{k:08d}.png"), image)
    (folder / "groundtruth.txt").write_text("10,10,8,8\n" * frames)
    (folder / "absence.label").write_text("0\n" * frames)
    (folder / "meta.json").write_text('{"mm_per_px": [0.1, 0.1], "fps": 30, "medium": "phantom"}\n')


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    for name in ("a", "b"):
        _sequence(root / "data" / name)
    (root / "data" / "list.txt").write_text("a\nb\n")
    (root / "scenario.toml").write_text(SCENARIO)
    assert cli_main(["run", str(root / "scenario.toml"), "--out", str(root / "run"), "--json"]) in (0, 1)
    return root


def _copy(workspace: Path) -> Path:
    """A fresh copy of the workspace for one example (the examples may break its files)."""
    target = Path(tempfile.mkdtemp(prefix="needle-fuzz-"))
    for name in ("data", "run"):
        shutil.copytree(workspace / name, target / name)
    shutil.copy(workspace / "scenario.toml", target / "scenario.toml")
    return target


def _needle(argv: list[str], capsys, timeout: float = 120.0) -> tuple[int, str]:
    """Run `needle argv` in this process; (exit code, stderr). An exception escaping main() is the
    traceback this file exists to prevent, so it fails the test; so does a command that hangs."""
    outcome: dict = {}

    def target():
        try:
            outcome["code"] = cli_main(argv)
        except SystemExit as exc:           # argparse's own usage errors
            outcome["code"] = exc.code
        except BaseException as exc:   # noqa: BLE001
            outcome["error"] = exc
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    assert not thread.is_alive(), f"needle {' '.join(argv)}: still running after {timeout} s"
    if "error" in outcome:
        raise AssertionError(f"needle {' '.join(argv)} raised {type(outcome['error']).__name__}: "
                             f"{outcome['error']}") from outcome["error"]
    captured = capsys.readouterr()
    return outcome["code"], captured.err


def _assert_clean(argv, code, err) -> None:
    assert "Traceback" not in err, err
    assert code in (0, 1, 2), (argv, code, err)
    if code == 2:
        lines = [line for line in err.strip().splitlines() if line.strip()]
        errors = [line for line in lines if " error: " in line or line.startswith("usage:")]
        assert lines and " error: " in lines[-1], (argv, err)
        assert len([line for line in errors if " error: " in line]) == 1, (argv, err)


# ------------------------------------------------------------------ argument values
NUMBERS = st.one_of(st.integers(-2**70, 2**70).map(str),
                    st.sampled_from(["nan", "inf", "-inf", "1e309", "1e-300", "0", "-0", "0x10", "", " ", "1_0"]),
                    st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.text(alphabet="0123456789.-+eEnaif,x ", max_size=12))

FLAGS = {
    "run": ["--duration", "--seed", "--igtl-port"],
    "eval": ["--max-sequences"],
    "track": ["--max-frames", "--init-box"],
    "calibrate": ["--probe-every", "--max-frames", "--max-sequences", "--seed"],
}


def _argv(command: str, root: Path, flag: str, value: str) -> list[str]:
    out = str(root / "out")
    base = {"run": ["run", str(root / "scenario.toml"), "--check"],
            "eval": ["eval", "--data", str(root / "data"), "--out", out, "--tracker", "ncc", "--json"],
            "track": ["track", "--data", str(root / "data" / "a"), "--out", out, "--tracker", "ncc", "--no-video",
                      "--json"],
            "calibrate": ["calibrate", "--data", str(root / "data"), "--max-frames", "3", "--json"]}[command]
    return base + [f"{flag}={value}"]


CASES = [(command, flag) for command, flags in sorted(FLAGS.items()) for flag in flags]


@example(case=("run", "--duration"), value="nan")
@example(case=("run", "--duration"), value="-5")
@example(case=("run", "--seed"), value="-1")
@example(case=("track", "--init-box"), value="nan,1,2,3")
@example(case=("track", "--max-frames"), value="0")
@example(case=("eval", "--max-sequences"), value="-1")
@given(case=st.sampled_from(CASES), value=NUMBERS)
@FUZZ
def test_any_argument_value_is_handled_or_one_line(workspace, capsys, case, value):
    command, flag = case
    root = _copy(workspace)
    try:
        argv = _argv(command, root, flag, value)
        code, err = _needle(argv, capsys)
        _assert_clean(argv, code, err)
    finally:
        shutil.rmtree(root, ignore_errors=True)


# ------------------------------------------------------------------ file contents
FILES = {
    "eval": ["data/a/groundtruth.txt", "data/a/absence.label", "data/a/meta.json", "data/list.txt",
             "data/a/00000002.png"],
    "track": ["data/a/groundtruth.txt", "data/a/meta.json", "data/a/00000003.png"],
    "replay": ["run/scenario.json", "run/log.mcap"],
    "run": ["scenario.toml"],
}


def _mutate(original: bytes, how: str, blob: bytes, at: float) -> bytes:
    cut = int(at * len(original))
    if how == "replace":
        return blob
    if how == "truncate":
        return original[:cut]
    if how == "overwrite":
        return original[:cut] + blob + original[cut + len(blob):]
    return original[:cut] + blob + original[cut:]          # insert


BLOBS = st.one_of(st.binary(max_size=64),
                  st.sampled_from([b"\xff\xfe\x00bad", b"-1", b"nan", b"Infinity", b"[true, true]", b"../..",
                                   b'{"mm_per_px": [true, true]}', b"seed = -1\n", b"0,0,0,0\n", b"\x00" * 64]),
                  st.text(max_size=40).map(str.encode))


FILE_CASES = [(command, name) for command, names in sorted(FILES.items()) for name in names]


@example(case=("eval", "data/a/groundtruth.txt"), how="replace", blob=b"\x80", at=0.0)
@example(case=("replay", "run/scenario.json"), how="truncate", blob=b"", at=0.5)
@example(case=("replay", "run/log.mcap"), how="overwrite", blob=bytes(64), at=0.5)
@example(case=("run", "scenario.toml"), how="replace", blob=b"seed = -1\n", at=0.0)
@given(case=st.sampled_from(FILE_CASES), how=st.sampled_from(["replace", "truncate", "overwrite", "insert"]),
       blob=BLOBS, at=st.floats(0, 1))
@FUZZ
def test_any_file_content_is_handled_or_one_line(workspace, capsys, case, how, blob, at):
    command, name = case
    root = _copy(workspace)
    try:
        path = root / name
        path.write_bytes(_mutate(path.read_bytes(), how, blob, at))
        argv = {"eval": ["eval", "--data", str(root / "data"), "--out", str(root / "out"), "--tracker", "ncc",
                         "--json"],
                "track": ["track", "--data", str(root / "data" / "a"), "--out", str(root / "out"), "--tracker", "ncc",
                          "--no-video", "--json"],
                "replay": ["replay", str(root / "run"), "--json"],
                "run": ["run", str(root / "scenario.toml"), "--check"]}[command]
        code, err = _needle(argv, capsys)
        _assert_clean(argv, code, err)
    finally:
        shutil.rmtree(root, ignore_errors=True)


# ------------------------------------------------------------------ the cases found by hand, pinned
def _write(relative: str, content: bytes):
    def setup(root: Path) -> None:
        (root / relative).write_bytes(content)
    return setup


def _fifo(relative: str):
    def setup(root: Path) -> None:
        path = root / relative
        path.unlink(missing_ok=True)
        os.mkfifo(path)
    return setup


def _scenario_with(old: str, new: str):
    assert old in SCENARIO
    def setup(root: Path) -> None:
        (root / "scenario.toml").write_text(SCENARIO.replace(old, new, 1))
    return setup


def _no_setup(root: Path) -> None:
    pass


EVAL = ["eval", "--data", "{root}/data", "--out", "{root}/out", "--tracker", "ncc"]
TRACK = ["track", "--data", "{root}/data/a", "--out", "{root}/out", "--tracker", "ncc", "--no-video"]
TRACK_MODEL = ["track", "--data", "{root}/data/a", "--out", "{root}/out", "--random-weights", "lite", "--no-video"]
RUN_CHECK = ["run", "{root}/scenario.toml", "--check"]

# (id, setup, argv, what the one error line must say)
PINNED = [
    ("non-utf8-groundtruth", _write("data/a/groundtruth.txt", b"10,10,8,8\n\xff\xfe\n"), EVAL, "not UTF-8"),
    ("non-utf8-absence", _write("data/a/absence.label", b"0\n\xe9\n"), EVAL, "not UTF-8"),
    ("non-utf8-list", _write("data/list.txt", b"a\n\xff\n"), EVAL, "not UTF-8"),
    ("scenario-seed-minus-1", _scenario_with("seed = 3", "seed = -1"), RUN_CHECK, "seed"),
    ("cli-seed-minus-1", _no_setup, ["run", "--seed", "-1", "--check"], "--seed"),
    ("cli-duration-nan", _no_setup, ["run", "--duration", "nan", "--check"], "clock.duration"),
    ("train-seed-minus-1", _no_setup, ["train", "--data", "{root}/data", "--out", "{root}/out", "--seed", "-1"],
     "--seed"),
    ("synth-seed-minus-1", _no_setup, ["synth", "--out", "{root}/out", "--seed", "-1"], "--seed"),
    ("replay-broken-scenario-json", _write("run/scenario.json", b'{"control": {'), ["replay", "{root}/run"],
     "not valid JSON"),
    ("replay-scenario-json-a-list", _write("run/scenario.json", b"[]"), ["replay", "{root}/run"], "scenario.json"),
    ("replay-scenario-json-empty-object", _write("run/scenario.json", b"{}"), ["replay", "{root}/run"],
     "scenario.json"),
    ("replay-scenario-json-non-utf8", _write("run/scenario.json", b"\xff\xfe{}"), ["replay", "{root}/run"],
     "not valid JSON"),
    ("device-unknown", _no_setup, TRACK_MODEL + ["--device", "tpu"], "--device tpu"),
    ("init-box-nan", _no_setup, TRACK + ["--init-box", "nan,1,2,3"], "--init-box"),
    ("init-box-inf-size", _no_setup, TRACK + ["--init-box", "1,1,inf,3"], "--init-box"),
    ("track-max-frames-0", _no_setup, TRACK + ["--max-frames", "0"], "--max-frames"),
    ("eval-max-sequences-minus-1", _no_setup, EVAL + ["--max-sequences", "-1"], "--max-sequences"),
    ("frame-fifo", _fifo("data/a/00000002.png"), EVAL, "not regular files"),
    ("meta-mm-per-px-booleans", _write("data/a/meta.json", b'{"mm_per_px": [true, true]}'), EVAL, "mm_per_px"),
    ("meta-mm-per-px-infinity", _write("data/a/meta.json", b'{"mm_per_px": [Infinity, 1]}'), EVAL, "mm_per_px"),
    ("box-zero-width", _write("data/a/groundtruth.txt", b"10,10,8,8\n10,10,0,8\n10,10,8,8\n10,10,8,8\n"), EVAL,
     "zero or negative"),
    ("list-outside", _write("data/list.txt", b"a\n../../etc\n"), EVAL, "outside the dataset"),
    ("physics-dt-1e-300", _scenario_with("[world]\n", "[world]\nphysics_dt = 1e-300\n"), RUN_CHECK, "physics_dt"),
    ("source-fps-1e9", _scenario_with("[output]\n", "[source]\nfps = 1e9\n[output]\n"), RUN_CHECK, "fps"),
]


def _unblock_fifos(root: Path) -> None:
    for path in root.rglob("*"):
        if path.is_fifo():
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass


@pytest.mark.parametrize("setup,argv,says", [p[1:] for p in PINNED], ids=[p[0] for p in PINNED])
def test_pinned_inputs_give_one_error_line(workspace, capsys, setup, argv, says):
    root = _copy(workspace)
    try:
        setup(root)
        argv = [part.format(root=root) for part in argv]
        watchdog = threading.Timer(60.0, _unblock_fifos, args=(root,))   # a regression must not hang the suite
        watchdog.start()
        try:
            code, err = _needle(argv, capsys, timeout=90.0)
        finally:
            watchdog.cancel()
        _assert_clean(argv, code, err)
        assert code == 2, (argv, code, err)
        assert says in err.strip().splitlines()[-1], err
    finally:
        shutil.rmtree(root, ignore_errors=True)


def test_cuda_on_a_cpu_only_torch_is_one_line(workspace, capsys):
    import torch
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    root = _copy(workspace)
    try:
        argv = [part.format(root=root) for part in TRACK_MODEL] + ["--device", "cuda"]
        code, err = _needle(argv, capsys)
        _assert_clean(argv, code, err)
        assert code == 2 and "sees no CUDA GPU" in err
    finally:
        shutil.rmtree(root, ignore_errors=True)


@example(argv=["bench", "nothing"])
@given(argv=st.lists(st.sampled_from(["--out", "--data", "--seed", "--json", "-1", "nan", "x", "--suite",
                                      "--duration", "--tracker", "=", "--", "-h"]), max_size=4))
@FUZZ
def test_any_word_salad_after_a_subcommand_is_handled(capsys, argv):
    if "-h" in argv:
        return                          # --help prints and exits 0: not an error
    here = os.getcwd()
    scratch = tempfile.mkdtemp(prefix="needle-fuzz-cwd-")
    os.chdir(scratch)                   # a stray --out lands here, not in the repository
    try:
        for command in ("bench", "synth", "train", "calibrate"):
            words = [command] + argv
            if command == "synth":
                words += ["--max-frames", "-1"]               # the last one counts: never a real export
            if command in ("train", "calibrate"):
                words += ["--data", "/nonexistent/needle-fuzz"]
            code, err = _needle(words, capsys)
            _assert_clean(words, code, err)
    finally:
        os.chdir(here)
        shutil.rmtree(scratch, ignore_errors=True)
