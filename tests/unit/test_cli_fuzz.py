"""Fuzz the command line: bad files and bad flag values at every subcommand end cleanly.

Every case calls :func:`headsync.controller.cli.main` in-process with a generated bad file
(truncated or header-only WAV, random bytes, non-UTF-8 text, a CSV with wrong columns, NaN,
huge values or time that does not increase, a TOML with wrong types, unknown keys or huge
numbers, an empty file, a folder where a file is expected) or a bad flag value (negative,
zero, NaN, inf, huge, not a number, an unknown choice) and checks the contract of
docs/design.md: exit 2 (bad input) or 1 (runtime failure), one line on stderr besides log
lines, no traceback, and never an "internal error" (an unexpected exception) on bad input.

Every case is built so that it must fail, and fails before any long work starts (no video is
rendered, no corpus generated, no model trained, no port opened that exists). A case whose
input may happen to be valid says so (``may_succeed``) and only has to end cleanly. A
watchdog (SIGALRM) turns a hang into a failure naming the argv.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import signal
import struct
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from headsync.controller.cli import main
from headsync.controller.telemetry import COLUMNS, MAGIC, SUMMARY
from tests.helpers import REPO_ROOT

CONFIG = REPO_ROOT / "config" / "default.toml"
PROFILE = REPO_ROOT / "config" / "robots" / "xl430_head.toml"
LOG_PREFIXES = ("INFO ", "WARNING ")  # cli.py: "%(levelname)s %(name)s: %(message)s"
CASE_TIMEOUT_S = 20.0
FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class CaseHung(BaseException):
    """A case ran longer than CASE_TIMEOUT_S (a BaseException, so cli.main cannot eat it)."""


# --- running one case ----------------------------------------------------------------------


@dataclass
class Case:
    """One command line to run, with the files it needs (written into a fresh folder)."""

    argv: list[str]
    files: dict[str, bytes | None] = field(default_factory=dict)  # name -> bytes, None = folder
    may_succeed: bool = False


def invoke(argv: list[str], stdin: str = "") -> tuple[int, str]:
    """Run ``headsync ARGV`` in-process (reading ``stdin``); returns (exit code, stderr)."""
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    for h in saved_handlers:
        root.removeHandler(h)  # so that cli.main's basicConfig logs into this case's stderr
    err, out = io.StringIO(), io.StringIO()

    def hung(signum, frame):
        raise CaseHung(f"headsync {' '.join(argv)}: still running after {CASE_TIMEOUT_S} s")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.setitimer(signal.ITIMER_REAL, CASE_TIMEOUT_S)
    saved_stdin = sys.stdin
    sys.stdin = io.StringIO(stdin)
    # what C libraries and child processes (libmpg123, ffmpeg) write to file descriptor 2
    # reaches the user's terminal too, so it is part of stderr here
    fd_err = tempfile.TemporaryFile()  # noqa: SIM115 (closed in the finally below)
    saved_fd2 = os.dup(2)
    os.dup2(fd_err.fileno(), 2)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                rc = main(argv)
            except SystemExit as exc:  # argparse
                rc = exc.code if isinstance(exc.code, int) else 2
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        os.dup2(saved_fd2, 2)
        os.close(saved_fd2)
        sys.stdin = saved_stdin
        fd_err.seek(0)
        native = fd_err.read().decode(errors="replace")
        fd_err.close()
        for h in root.handlers[:]:
            root.removeHandler(h)
        for h in saved_handlers:
            root.addHandler(h)
        root.setLevel(saved_level)
    return rc, native + err.getvalue()


def check_one_line_failure(argv: list[str], rc: int, stderr: str, may_succeed: bool = False
                           ) -> None:
    """The CLI contract for bad input: exit 1 or 2, one clean line, no internal error."""
    shown = f"headsync {' '.join(argv)}\n--- exit {rc}, stderr:\n{stderr}"
    assert "Traceback" not in stderr, shown
    lines = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith(LOG_PREFIXES)]
    if may_succeed and rc == 0:
        return
    assert rc in (1, 2), shown
    assert len(lines) == 1, shown
    assert lines[0].startswith("headsync"), shown
    if rc == 1:
        assert "internal error" not in lines[0], shown


@contextlib.contextmanager
def case_folder(files: dict[str, bytes | None]) -> Iterator[Path]:
    """A fresh folder holding ``files``, made the working directory for the case."""
    d = Path(tempfile.mkdtemp(prefix="headsync-fuzz-"))
    try:
        for name, content in files.items():
            p = d / name
            if content is None:
                p.mkdir(parents=True, exist_ok=True)
            else:
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(content)
        with contextlib.chdir(d):
            yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def run_case(case: Case) -> None:
    """Write the case's files, run it with ``{d}`` replaced by the folder, check the result."""
    with case_folder(case.files) as d:
        argv = [a.replace("{d}", str(d)) for a in case.argv]
        rc, stderr = invoke(argv)
        check_one_line_failure(argv, rc, stderr, case.may_succeed)


# --- bad files -----------------------------------------------------------------------------


def wav_header(fmt: int, channels: int, rate: int, bits: int, data_len: int) -> bytes:
    """A 44-byte RIFF/WAVE header with the given fields (not checked: they may be nonsense)."""
    block = max(channels * bits // 8, 0) & 0xFFFF
    byte_rate = (rate * block) & 0xFFFFFFFF
    return struct.pack("<4sI4s4sIHHIIHH4sI", b"RIFF", (36 + data_len) & 0xFFFFFFFF, b"WAVE",
                       b"fmt ", 16, fmt, channels & 0xFFFF, rate & 0xFFFFFFFF, byte_rate,
                       block, bits, b"data", data_len & 0xFFFFFFFF)


@st.composite
def bad_wav(draw) -> bytes:
    """A WAV that is truncated, header-only, nonsense in its header, or a few ms long."""
    kind = draw(st.sampled_from(["header_only", "truncated", "tiny", "bad_fields", "cut",
                                 "riff_junk"]))
    if kind == "riff_junk":
        return b"RIFF" + draw(st.binary(max_size=200))
    fmt, channels, rate, bits = 1, 1, 16000, 16
    if kind == "bad_fields":
        fmt = draw(st.sampled_from([0, 1, 2, 3, 0xFFFE, 0x55]))
        channels = draw(st.sampled_from([0, 1, 2, 255, 65535]))
        rate = draw(st.sampled_from([0, 1, 7, 100, 8000, 16000, 44100, 4294967295]))
        bits = draw(st.sampled_from([0, 1, 7, 8, 16, 24, 32, 64]))
    n = draw(st.integers(0, 24)) * 2
    payload = draw(st.binary(min_size=n, max_size=n))
    if kind == "header_only":
        return wav_header(fmt, channels, rate, bits, draw(st.integers(1, 10**6)))
    if kind == "truncated":
        return wav_header(fmt, channels, rate, bits, n + draw(st.integers(2, 10**6))) + payload
    if kind == "cut":
        whole = wav_header(fmt, channels, rate, bits, n) + payload
        return whole[:draw(st.integers(0, 43))]
    return wav_header(fmt, channels, rate, bits, n) + payload  # tiny or bad_fields


NON_UTF8 = st.sampled_from([b"\xff\xfe", b"\x80", b"\xc3\x28", b"\xed\xa0\x80", b"\xe9t\xe9"])


@st.composite
def non_utf8_text(draw, head: bytes = b"") -> bytes:
    """Text with bytes that are not UTF-8 somewhere (Latin-1, a UTF-16 mark, stray bytes)."""
    before = draw(st.text(alphabet="abc,=0123.\n #[]", max_size=40)).encode()
    after = draw(st.text(alphabet="abc,=0123.\n", max_size=40)).encode()
    return head + before + draw(NON_UTF8) + after


GOOD_CELLS = ["0", "0.01", "-0.5", "1", "3.14159"]
BAD_CELLS = ["nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e400", "", "abc", "0x10", " ",
             "1,5", "--1"]
MOTION_HEADERS = ["time,rx,ry,rz", "time,rx,ry", "a,b,c,d", "time,rx,ry,rz,extra",
                  "rx,ry,rz,time", " time, rx, ry, rz", "time;rx;ry;rz", "TIME,RX,RY,RZ", ""]


@st.composite
def bad_motion_csv(draw) -> bytes:
    """A motion CSV (time,rx,ry,rz) with something wrong: columns, shapes, values or time."""
    header = draw(st.sampled_from(MOTION_HEADERS))
    n = draw(st.integers(0, 8))
    time_kind = draw(st.sampled_from(["constant", "decreasing", "repeated", "jitter", "huge",
                                      "bad", "ok"]))
    rows = []
    for i in range(n):
        t = {"constant": 0.0, "decreasing": 1.0 - 0.01 * i, "repeated": 0.01 * (i // 2),
             "jitter": 0.01 * i + (0.004 if i % 3 == 1 else 0.0), "huge": 1e300 * (i + 1),
             "ok": 0.01 * i}.get(time_kind)
        cells = [draw(st.sampled_from(BAD_CELLS)) if t is None else repr(t)]
        width = draw(st.sampled_from([3, 3, 3, 0, 1, 2, 5]))
        cells += [draw(st.sampled_from(GOOD_CELLS + BAD_CELLS)) for _ in range(width)]
        rows.append(",".join(cells))
    if time_kind == "ok" and header == "time,rx,ry,rz" and n > 0:
        # a well-formed file must still be bad: a huge or non-finite value in one row
        k = draw(st.integers(0, n - 1))
        rows[k] = f"{0.01 * k!r},{draw(st.sampled_from(BAD_CELLS))},0,0"
    return ("\n".join([header, *rows]) + draw(st.sampled_from(["\n", "", "\r\n"]))).encode()


def valid_motion_csv(rows: int = 40) -> bytes:
    """A small well-formed motion CSV."""
    lines = ["time,rx,ry,rz"]
    lines += [f"{0.01 * i:.6f},{0.05 * math.sin(i / 5):.6f},{0.03 * math.cos(i / 7):.6f},0.01"
              for i in range(rows)]
    return ("\n".join(lines) + "\n").encode()


def telemetry_row(draw, cells: list[str] | None = None) -> str:
    """One telemetry row of plausible values."""
    if cells is None:
        cells = []
        for name in COLUMNS:
            if name == "phase":
                cells.append(draw(st.sampled_from(["run", "dropped", "ramp_in", "ramp_out"])))
            elif name in ("tick", "frame", "late"):
                cells.append(str(draw(st.integers(0, 3))))
            else:
                cells.append(draw(st.sampled_from(["0", "0.5", "-1.25", "nan", "1e300"])))
    return ",".join(cells)


@st.composite
def bad_telemetry(draw) -> bytes:
    """A telemetry CSV with one defect: magic, metadata, columns, a cell or the summary."""
    defect = draw(st.sampled_from(["no_magic", "meta_json", "meta_not_object", "meta_types",
                                   "header", "float_cell", "int_cell", "summary", "no_rows",
                                   "non_utf8", "huge_only"]))
    meta: object = {"input": "x.wav", "mode": "paper", "backend": "dry-run", "lookahead_ms": 250}
    if defect == "meta_not_object":
        meta = draw(st.sampled_from([[1, 2], "text", 3, None]))
    if defect == "meta_types":
        meta = {"lookahead_ms": draw(st.sampled_from(["fast", None, [1], {"a": 1}])),
                "mode": draw(st.sampled_from([1, None, ["x"]]))}
    first = MAGIC + (draw(st.sampled_from(["{", "{'a': 1}", "nan", "[1,"]))
                     if defect == "meta_json" else json.dumps(meta))
    if defect == "no_magic":
        first = draw(st.sampled_from(["# headsync telemetr", "tick,t", "", "# other {}"]))
    header = ",".join(COLUMNS)
    if defect == "header":
        cols = list(COLUMNS)
        del cols[draw(st.integers(0, len(cols) - 1))]
        header = ",".join(cols)
    rows = [telemetry_row(draw) for _ in range(draw(st.integers(0 if defect == "no_rows" else 1,
                                                                 0 if defect == "no_rows" else 4)))]
    if defect in ("float_cell", "int_cell"):
        cells = rows[0].split(",")
        if defect == "float_cell":
            k = draw(st.sampled_from([i for i, n in enumerate(COLUMNS)
                                      if n not in ("phase", "tick", "frame", "late")]))
            cells[k] = draw(st.sampled_from(["abc", "", "1.2.3", "0x", "--"]))
        else:
            k = draw(st.sampled_from([COLUMNS.index(n) for n in ("tick", "frame", "late")]))
            cells[k] = draw(st.sampled_from(["1.5", "abc", "", "nan", "1e3"]))
        rows[0] = ",".join(cells)
    if defect == "huge_only":
        rows = [telemetry_row(draw, ["0", "1e308", "run", "0", *(["1e308"] * 19), "0",
                                     "1e308"]) for _ in range(3)]
    lines = [first, header, *rows]
    if defect == "summary":
        lines.append(SUMMARY + draw(st.sampled_from(["{", "[1,", "nan]", "{'x': 1}"])))
    data = ("\n".join(lines) + "\n").encode()
    if defect == "non_utf8":
        data = data[:len(first)] + draw(NON_UTF8) + data[len(first):]
    return data


BAD_TOML_VALUES = ['"x"', "-1", "0", "nan", "inf", "-inf", "1e400", "99999999999999999999999",
                   "-99999999999999999999999", "true", "[1, 2]", "{ a = 1 }", "1979-05-27",
                   '""', "[]", "1e-400", "0.5", '"/nonexistent/file.onnx"']


@st.composite
def bad_toml(draw, base: Path | None = None) -> bytes:
    """A shipped config or profile with a value replaced, an unknown key, or broken syntax."""
    text = (base or draw(st.sampled_from([CONFIG, PROFILE]))).read_text()
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 2))):
        how = draw(st.sampled_from(["value", "value", "value", "unknown", "syntax", "duplicate",
                                    "non_utf8", "cut", "table"]))
        assigns = [i for i, ln in enumerate(lines) if "=" in ln and not ln.startswith("#")]
        if how == "value" and assigns:
            i = draw(st.sampled_from(assigns))
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {draw(st.sampled_from(BAD_TOML_VALUES))}"
        elif how == "unknown":
            i = draw(st.integers(0, len(lines)))
            lines.insert(i, f"zz_unknown_{draw(st.integers(0, 9))} = 1")
        elif how == "syntax":
            lines.insert(draw(st.integers(0, len(lines))),
                         draw(st.sampled_from(["[[", "x = ", "= 1", "[a.", 'k = "open', "]"])))
        elif how == "duplicate" and assigns:
            i = draw(st.sampled_from(assigns))
            lines.insert(i + 1, lines[i])
        elif how == "table":
            lines.append(draw(st.sampled_from(["[joints.neck]\nid = 4", "[audio.extra]\nx = 1",
                                               "[joints]\npan = 1", "runtime = 5"])))
        elif how == "non_utf8":
            i = draw(st.integers(0, len(lines) - 1))
            lines[i] = lines[i] + "\udcff"
        elif how == "cut":
            lines = lines[:draw(st.integers(0, len(lines)))]
    return "\n".join(lines).encode("utf-8", "surrogateescape")


def random_bytes() -> st.SearchStrategy[bytes]:
    """A few hundred bytes of anything."""
    return st.binary(max_size=300)


# a bad file of any kind, with a name whose suffix suits a role (audio, motion, toml, ...)
ANY_BAD = st.one_of(bad_wav(), random_bytes(), non_utf8_text(), bad_motion_csv(),
                    bad_telemetry(), st.just(b""), st.just(None))


def bad_file(kind: Callable[[], st.SearchStrategy[bytes | None]]) -> st.SearchStrategy:
    """The role's own bad files, mixed with bad files of every other kind."""
    return st.one_of(kind(), kind(), ANY_BAD)


# --- bad flag values -----------------------------------------------------------------------


NONNUMERIC = st.sampled_from(["abc", "", " ", "1,5", "0x10", "1e", "--", "one", "1_0x"])
NONFINITE = st.sampled_from(["nan", "NaN", "inf", "-inf", "Infinity", "1e309", "-1e309"])
NEGATIVE = st.one_of(st.sampled_from(["-1", "-0.5", "-1e-9", "-1e308"]),
                     st.integers(max_value=-1).map(str))
HUGE = st.one_of(st.sampled_from(["1e308", "99999999999999999999999999", "4294967296"]),
                 st.integers(min_value=10**7, max_value=10**40).map(str))
NOT_INT = st.sampled_from(["1.5", "2.0", "1e3", "nan", "inf"])


def bad_value(*kinds: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    """One of the given kinds of bad value."""
    return st.one_of(*kinds)


def flag(name: str, value: str) -> list[str]:
    """``--name=value`` (so a value starting with '-' is not taken for a flag)."""
    return [f"{name}={value}"]


UNKNOWN_CHOICE = st.sampled_from(["bogus", "", "AE", "paper ", "none,none", "mva;", "0"])


# --- sim -----------------------------------------------------------------------------------


SIM_FLAGS = {
    "--width": bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0"), st.just("65")),
    "--height": bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0"), st.just("100")),
    "--fps": bad_value(NONNUMERIC, NEGATIVE, HUGE, st.just("0"), st.just("30")),
    "--camera": UNKNOWN_CHOICE,
    "--mode": UNKNOWN_CHOICE,
    "--filter": UNKNOWN_CHOICE.filter(lambda v: v != ""),
    "--compare": st.sampled_from([",", "ae,ae", "mva,bogus", " , ", "none,none"]),
}


@st.composite
def sim_cases(draw) -> Case:
    """``sim`` of a bad audio/motion file, a bad config/profile, or a bad flag value."""
    out = ["--out", "{d}/out", "--no-video"]
    which = draw(st.sampled_from(["input", "input", "config", "profile", "flag"]))
    if which == "input":
        suffix = draw(st.sampled_from([".wav", ".csv", ".flac", ".mp3", ".ogg", ""]))
        content = draw(bad_file(bad_motion_csv if suffix == ".csv" else bad_wav))
        return Case(["sim", f"{{d}}/in{suffix}", *out], {f"in{suffix}": content})
    files = {"motion.csv": valid_motion_csv()}
    if which in ("config", "profile"):
        content = draw(bad_file(lambda: bad_toml(CONFIG if which == "config" else PROFILE)))
        files[f"{which}.toml"] = content
        return Case(["sim", "{d}/motion.csv", *out, f"--{which}", f"{{d}}/{which}.toml"],
                    files, may_succeed=True)
    name = draw(st.sampled_from(sorted(SIM_FLAGS)))
    argv = ["sim", "{d}/motion.csv", "--out", "{d}/out", *flag(name, draw(SIM_FLAGS[name]))]
    return Case(argv, files)


# --- predict and run -----------------------------------------------------------------------


@st.composite
def predict_cases(draw) -> Case:
    """``predict`` of a bad audio file, with a bad config or bad outputs."""
    suffix = draw(st.sampled_from([".wav", ".wav", ".flac", ".mp3", ".csv", ""]))
    files = {f"in{suffix}": draw(bad_file(bad_wav))}
    argv = ["predict", f"{{d}}/in{suffix}",
            draw(st.sampled_from(["{d}/out.csv", "{d}", "{d}/missing/out.csv",
                                  f"{{d}}/in{suffix}"]))]
    extra = draw(st.sampled_from(["", "config", "filter", "mode", "joints", "raw"]))
    if extra == "config":
        files["c.toml"] = draw(bad_file(lambda: bad_toml(CONFIG)))
        argv += ["--config", "{d}/c.toml"]
    elif extra in ("filter", "mode"):
        argv += flag(f"--{extra}", draw(UNKNOWN_CHOICE))
    elif extra in ("joints", "raw"):
        argv += [f"--{extra}", draw(st.sampled_from(["{d}", "{d}/out.csv", "{d}/x/y.csv"]))]
    return Case(argv, files)


@st.composite
def run_cases(draw) -> Case:
    """``run --backend dry-run --duration 0.2`` of a bad input, config, profile or flag."""
    files: dict[str, bytes | None] = {}
    argv = ["run", "--backend", "dry-run", "--quiet", "--port", "{d}/rec.csv"]
    which = draw(st.sampled_from(["input", "input", "config", "profile", "duration", "filter",
                                  "mode", "telemetry", "summary", "backend", "tts"]))
    if which == "tts":
        argv += ["--input", draw(st.sampled_from(["tts:", "tts: ", "tts:\t"]))]
    else:
        suffix = draw(st.sampled_from([".wav", ".flac", ".csv", ""]))
        files[f"in{suffix}"] = draw(bad_file(bad_wav).filter(lambda b: b is None or len(b) < 44
                                                             or not b.startswith(b"RIFF")))
        argv += ["--input", f"{{d}}/in{suffix}"]
    argv += ["--duration", "0.2"] if which != "duration" else flag(
        "--duration", draw(bad_value(NONNUMERIC, NONFINITE, NEGATIVE, st.just("0"))))
    if which in ("config", "profile"):
        files[f"{which}.toml"] = draw(bad_file(lambda: bad_toml(
            CONFIG if which == "config" else PROFILE)))
        argv += [f"--{which}", f"{{d}}/{which}.toml"]
    elif which in ("filter", "mode", "backend"):
        argv += flag(f"--{which}", draw(UNKNOWN_CHOICE))
    elif which in ("telemetry", "summary"):
        argv += [f"--{'summary-json' if which == 'summary' else which}",
                 draw(st.sampled_from(["{d}", "{d}/missing/x.csv"]))]
    return Case(argv, files)


# --- filter, noise, evaluate ---------------------------------------------------------------


FILTER_FLAGS = {  # flag -> (method it applies to, bad values)
    "--window": ("mva", bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0"))),
    "--sigma": ("gaussian", bad_value(NONNUMERIC, NONFINITE, NEGATIVE, HUGE, st.just("0"))),
    "--order": ("savgol", bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT)),
    "--min-cutoff": ("one_euro", bad_value(NONNUMERIC, NONFINITE, NEGATIVE, st.just("0"))),
    "--beta": ("one_euro", bad_value(NONNUMERIC, NONFINITE, NEGATIVE)),
    "--d-cutoff": ("one_euro", bad_value(NONNUMERIC, NONFINITE, NEGATIVE, st.just("0"))),
    "--method": ("mva", UNKNOWN_CHOICE),
}


@st.composite
def filter_cases(draw) -> Case:
    """``filter`` of a bad motion CSV, or of a good one with a bad parameter or config."""
    which = draw(st.sampled_from(["input", "input", "flag", "flag", "config", "match"]))
    if which == "input":
        return Case(["filter", "{d}/in.csv", "{d}/out.csv", "--method",
                     draw(st.sampled_from(["mva", "gaussian", "savgol", "one_euro", "none"]))],
                    {"in.csv": draw(bad_file(bad_motion_csv))})
    files: dict[str, bytes | None] = {"in.csv": valid_motion_csv()}
    if which == "match":
        files["other.csv"] = draw(bad_file(bad_motion_csv))
        return Case(["filter", "{d}/in.csv", "--match-hf-of", "{d}/other.csv"], files)
    if which == "config":
        files["c.toml"] = draw(bad_file(lambda: bad_toml(CONFIG)))
        return Case(["filter", "{d}/in.csv", "{d}/out.csv", "--config", "{d}/c.toml"], files,
                    may_succeed=True)
    name = draw(st.sampled_from(sorted(FILTER_FLAGS)))
    method, values = FILTER_FLAGS[name]
    argv = ["filter", "{d}/in.csv", "{d}/out.csv"]
    if name != "--method":
        argv += ["--method", method]
    return Case(argv + flag(name, draw(values)), files)


NOISE_FLAGS = {  # flag -> (kind, bad values)
    "--rate": ("dropout", bad_value(NONNUMERIC, NONFINITE, NEGATIVE, st.just("1.5"), HUGE)),
    "--window": ("dropout", bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0"))),
    "--sigma": ("gaussian", bad_value(NONNUMERIC, NONFINITE, NEGATIVE)),
    "--seed": ("gaussian", bad_value(NONNUMERIC, NEGATIVE, NOT_INT)),
    "--kind": ("dropout", UNKNOWN_CHOICE),
}


@st.composite
def noise_cases(draw) -> Case:
    """``noise`` of a bad motion CSV, or of a good one with a bad parameter."""
    if draw(st.booleans()):
        return Case(["noise", "{d}/in.csv", "{d}/out.csv", "--kind",
                     draw(st.sampled_from(["dropout", "gaussian"]))],
                    {"in.csv": draw(bad_file(bad_motion_csv))})
    name = draw(st.sampled_from(sorted(NOISE_FLAGS)))
    kind, values = NOISE_FLAGS[name]
    argv = ["noise", "{d}/in.csv", "{d}/out.csv"]
    if name != "--kind":
        argv += ["--kind", kind]
    return Case(argv + flag(name, draw(values)), {"in.csv": valid_motion_csv()})


@st.composite
def evaluate_cases(draw) -> Case:
    """``evaluate`` with a bad reference, prediction or voice-activity mask."""
    which = draw(st.sampled_from(["reference", "prediction", "vad", "length"]))
    files: dict[str, bytes | None] = {"ref.csv": valid_motion_csv(), "pred.csv": valid_motion_csv()}
    argv = ["evaluate", "{d}/ref.csv", "{d}/pred.csv"]
    if which == "length":
        files["pred.csv"] = valid_motion_csv(draw(st.integers(1, 39)))
    elif which == "vad":
        files["vad.csv"] = draw(bad_file(lambda: st.one_of(
            bad_motion_csv(), st.sampled_from([b"time,speaking\n0,2\n", b"time,speaking\n",
                                               b"time,speaking\n0,nan\n0.01,1\n",
                                               b"time,speaking\n0.01,1\n0,1\n"]))))
        argv += ["--vad", "{d}/vad.csv"]
    else:
        files[f"{which[:4]}.csv"] = draw(bad_file(bad_motion_csv))
    return Case(argv + (["--json"] if draw(st.booleans()) else []), files)


# --- telemetry, config ---------------------------------------------------------------------


@st.composite
def telemetry_cases(draw) -> Case:
    """``telemetry plot`` of a bad telemetry CSV."""
    out = draw(st.sampled_from([[], ["--out", "{d}/t.png"], ["--out", "{d}/missing/deep/x.png"]]))
    content = draw(bad_file(bad_telemetry))
    return Case(["telemetry", "plot", "{d}/t.csv", *out], {"t.csv": content})


@st.composite
def config_cases(draw) -> Case:
    """``config check`` of a bad TOML (a mutated one may turn out valid)."""
    content = draw(bad_file(bad_toml))
    return Case(["config", "check", "{d}/c.toml", *(["--json"] if draw(st.booleans()) else [])],
                {"c.toml": content}, may_succeed=True)


# --- corpus, train, report -----------------------------------------------------------------


@st.composite
def corpus_cases(draw) -> Case:
    """``corpus synth`` with bad numbers or folder, ``corpus stats`` of a bad corpus,
    ``corpus sample`` into a bad place."""
    action = draw(st.sampled_from(["synth", "synth", "stats", "stats", "sample"]))
    if action == "synth":
        name = draw(st.sampled_from(["--minutes", "--speakers", "--jobs", "--out"]))
        files: dict[str, bytes | None] = {}
        if name == "--out":
            files["busy/file.txt"] = b"x"
            out = draw(st.sampled_from(["{d}/busy", "{d}/busy/file.txt", "{d}/no/such/dir"]))
            return Case(["corpus", "synth", "--out", out, "--minutes", "0.01", "--quiet"],
                        files, may_succeed=out == "{d}/no/such/dir")
        values = {"--minutes": bad_value(NONNUMERIC, NONFINITE, NEGATIVE, HUGE, st.just("0")),
                  "--speakers": bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0")),
                  "--jobs": bad_value(NONNUMERIC, NEGATIVE, NOT_INT, st.just("0"))}[name]
        return Case(["corpus", "synth", "--out", "{d}/c", "--quiet",
                     *flag(name, draw(values))], files)
    if action == "stats":
        files = {"corpus/corpus.json": draw(st.one_of(
            random_bytes(), non_utf8_text(),
            st.sampled_from([b"{}", b"[]", b"{\"files\": 5}", b"null", b""])))}
        argv = ["corpus", "stats", draw(st.sampled_from(["{d}/corpus", "{d}/none",
                                                          "{d}/corpus/corpus.json"]))]
        if draw(st.booleans()):
            files["ref.json"] = draw(st.one_of(random_bytes(), st.sampled_from([b"{}", b"[1]"])))
            argv += ["--reference", "{d}/ref.json"]
        if draw(st.booleans()):
            argv += flag("--speakers", draw(st.sampled_from(["", ",", "nobody", "a,,b"])))
        return Case(argv, files)
    # (a missing folder is made, so it is no bad output; a folder under a file cannot be)
    out = draw(st.sampled_from(["{d}", "{d}/plain.txt/s.wav", "{d}/dir"]))
    return Case(["corpus", "sample", out], {"dir": None, "plain.txt": b"hello"})


@st.composite
def train_cases(draw) -> Case:
    """``train`` with bad numbers (checked first) or a corpus folder that is not one."""
    which = draw(st.sampled_from(["epochs", "threads", "none", "corpus", "corpus"]))
    files: dict[str, bytes | None] = {"empty": None, "plain.txt": b"hello"}
    argv = ["train", "--out", "{d}/models", "--no-progress"]
    if which == "epochs":
        argv += ["--synth", *flag("--epochs", draw(bad_value(NONNUMERIC, NEGATIVE, NOT_INT,
                                                            st.just("0"))))]
    elif which == "threads":
        argv += ["--synth", *flag("--threads", draw(bad_value(NONNUMERIC, NEGATIVE, NOT_INT,
                                                             st.just("0"))))]
    elif which == "corpus":
        files["c/corpus.json"] = draw(st.one_of(random_bytes(), non_utf8_text(),
                                                st.sampled_from([b"{}", b"[]", b"null"])))
        argv += ["--corpus", draw(st.sampled_from(["{d}/empty", "{d}/plain.txt", "{d}/none",
                                                   "{d}/c"]))]
    return Case(argv, files)


@st.composite
def report_cases(draw) -> Case:
    """``report`` with no corpus, a corpus that is not one, or no saved results."""
    files: dict[str, bytes | None] = {"m": None, "empty": None, "plain.txt": b"x"}
    if draw(st.booleans()):
        files["m/report_data/training.json"] = draw(st.one_of(
            random_bytes(), non_utf8_text(),
            st.sampled_from([b"{}", b"[]", b"{\"corpus\": 5}", b"{\"corpus\": null}"])))
    argv = ["report", "--out", draw(st.sampled_from(["{d}/m", "{d}/none", "{d}/plain.txt"]))]
    which = draw(st.sampled_from(["corpus", "default", "no-eval"]))
    if which == "corpus":
        argv += ["--corpus", draw(st.sampled_from(["{d}/empty", "{d}/plain.txt", "{d}/none"]))]
    elif which == "no-eval":
        argv += ["--no-eval"]
    return Case(argv, files)


# --- scan, servo, calibrate, emulate -------------------------------------------------------


PORTS = st.sampled_from(["{d}/no-such-port", "{d}/plain-file", "{d}/folder", "/dev/null", "",
                         "{d}/missing/ttyUSB0"])
PORT_FILES: dict[str, bytes | None] = {"plain-file": b"not a serial port", "folder": None}
BAUDS = bad_value(NONNUMERIC, NEGATIVE, HUGE, NOT_INT, st.just("0"), st.just("12345"))
IDS = bad_value(NONNUMERIC, NEGATIVE, NOT_INT, st.just("253"), st.just("100000"))


@st.composite
def scan_cases(draw) -> Case:
    """``scan`` of a port that is not one, or with a bad baud rate."""
    argv = ["scan", "--port", draw(PORTS)]
    extra = draw(st.sampled_from(["", "baud", "all"]))
    if extra == "baud":
        argv += flag("--baud", draw(BAUDS))
    elif extra == "all":
        argv += ["--all-bauds"]
    return Case(argv, dict(PORT_FILES))


@st.composite
def servo_cases(draw) -> Case:
    """``servo`` on a port that is not one, or with a bad ID, baud, state or new value."""
    argv = ["servo", "--port", draw(PORTS)]
    if draw(st.booleans()):
        argv += flag("--baud", draw(BAUDS))
    if draw(st.booleans()):
        argv += flag("--id", draw(IDS))
    action = draw(st.sampled_from(["info", "torque", "reboot", "set-id", "set-baud", "bogus"]))
    argv.append(action)
    if action == "torque":
        argv.append(draw(st.sampled_from(["on", "off", "maybe", ""])))
    elif action == "set-id":
        argv.append(draw(st.one_of(IDS, st.sampled_from(["2", "0"]))))
    elif action == "set-baud":
        argv.append(draw(st.one_of(BAUDS, st.sampled_from(["57600", "4500000"]))))
    return Case(argv, dict(PORT_FILES))


@st.composite
def calibrate_cases(draw) -> Case:
    """``calibrate --non-interactive`` with a bad profile, output, margin or port."""
    files = dict(PORT_FILES)
    argv = ["calibrate", "--non-interactive", "--port", draw(PORTS)]
    if draw(st.booleans()):
        files["p.toml"] = draw(bad_file(lambda: bad_toml(PROFILE)))
        argv += ["--profile", "{d}/p.toml"]
    else:
        argv += ["--profile", str(PROFILE)]
    argv += ["--out", draw(st.sampled_from(["{d}/mine.toml", "{d}/folder", "{d}/missing/x.toml",
                                            str(PROFILE)]))]
    which = draw(st.sampled_from(["", "min-span-deg", "margin-deg", "baud"]))
    if which == "min-span-deg":
        argv += flag("--min-span-deg", draw(bad_value(NONNUMERIC, NONFINITE, NEGATIVE, HUGE,
                                                      st.just("0"))))
    elif which == "margin-deg":
        argv += flag("--margin-deg", draw(bad_value(NONNUMERIC, NONFINITE, NEGATIVE, HUGE)))
    elif which == "baud":
        argv += flag("--baud", draw(BAUDS))
    if draw(st.booleans()):
        argv.append("--dry-run")
    return Case(argv, files)


@st.composite
def emulate_cases(draw) -> Case:
    """``emulate`` with a bad flag value (validated before it starts serving)."""
    files: dict[str, bytes | None] = {}
    name = draw(st.sampled_from(["--drop", "--duration", "--physics", "--seed", "--profile",
                                 "--fault", "--link"]))
    if name == "--profile":
        files["p.toml"] = draw(bad_file(lambda: bad_toml(PROFILE)))
        argv = ["emulate", "--profile", "{d}/p.toml", "--duration", "0.05"]
        return Case(argv, files, may_succeed=True)
    values = {
        "--drop": bad_value(NONNUMERIC, NONFINITE, NEGATIVE, st.just("1.5"), HUGE),
        "--duration": bad_value(NONNUMERIC, NONFINITE, NEGATIVE),
        "--physics": UNKNOWN_CHOICE,
        "--seed": bad_value(NONNUMERIC, NOT_INT),
        "--fault": st.sampled_from(["", "bogus", "drop=", "drop=2", "drop=nan", "delay=-1",
                                    "silent=abc", "hwerror=9:overload", "hwerror=1:bogus",
                                    "stall=77", "drop=0.1@-1", "drop=0.1@nan", "close@x"]),
        "--link": st.sampled_from(["{d}/missing/dir/link", "{d}/folder", ""]),
    }[name]
    argv = ["emulate", *flag(name, draw(values))]
    if name != "--duration":
        argv += ["--duration", "0.05"]
    return Case(argv, {"folder": None} if name == "--link" else files,
                may_succeed=name == "--link")


# --- the properties ------------------------------------------------------------------------


@FUZZ
@given(case=sim_cases())
def test_sim_rejects_bad_input_in_one_line(case: Case) -> None:
    """``sim``: bad audio, motion, config, profile and video flags."""
    run_case(case)


@settings(FUZZ, max_examples=120)
@given(case=st.one_of(predict_cases(), run_cases()))
def test_predict_and_run_reject_bad_input_in_one_line(case: Case) -> None:
    """``predict`` and ``run --backend dry-run``: bad audio, config, outputs and flags."""
    run_case(case)


@settings(FUZZ, max_examples=200)
@given(case=st.one_of(filter_cases(), noise_cases(), evaluate_cases()))
def test_motion_tools_reject_bad_input_in_one_line(case: Case) -> None:
    """``filter``, ``noise`` and ``evaluate``: bad motion CSVs and parameters."""
    run_case(case)


@settings(FUZZ, max_examples=150)
@given(case=st.one_of(telemetry_cases(), config_cases()))
def test_telemetry_and_config_reject_bad_files_in_one_line(case: Case) -> None:
    """``telemetry plot`` and ``config check``: bad telemetry and TOML files."""
    run_case(case)


@settings(FUZZ, max_examples=150)
@given(case=st.one_of(corpus_cases(), train_cases(), report_cases()))
def test_corpus_train_report_reject_bad_input_in_one_line(case: Case) -> None:
    """``corpus synth/stats/sample``, ``train`` and ``report``: checks before heavy work."""
    run_case(case)


@settings(FUZZ, max_examples=250)
@given(case=st.one_of(scan_cases(), servo_cases(), calibrate_cases()))
def test_servo_commands_reject_bad_input_in_one_line(case: Case) -> None:
    """``scan``, ``servo`` and ``calibrate``: ports that are not ports, bad numbers, bad files."""
    run_case(case)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="emulate needs a Linux pty")
@settings(FUZZ, max_examples=80)
@given(case=emulate_cases())
def test_emulate_rejects_bad_flags_in_one_line(case: Case) -> None:
    """``emulate``: bad flag values end it before (or right after) it starts serving."""
    run_case(case)


def test_the_checker_catches_an_internal_error_and_a_second_line() -> None:
    """The property can fail: an internal error, two lines or a traceback are refused."""
    with pytest.raises(AssertionError):
        check_one_line_failure(["x"], 1, "headsync x: failed: internal error: ValueError: y\n")
    with pytest.raises(AssertionError):
        check_one_line_failure(["x"], 2, "headsync x: error: a\nmore\n")
    with pytest.raises(AssertionError):
        check_one_line_failure(["x"], 0, "")
    check_one_line_failure(["x"], 2, "INFO headsync: note\nheadsync x: error: bad\n")


# --- the defects the fuzz found, each kept fixed by a plain example ------------------------


def wav_of(samples: int, rate: int = 16000) -> bytes:
    """A 16-bit mono WAV of ``samples`` small samples."""
    return wav_header(1, 1, rate, 16, 2 * samples) + b"\x01\x00" * samples


def test_sim_of_a_1_ms_wav_is_bad_input_not_an_internal_error() -> None:
    """``sim in.wav`` of 16 samples (1 ms) used to fail in the lag metric on zero frames."""
    with case_folder({"in.wav": wav_of(16)}) as d:
        rc, err = invoke(["sim", f"{d}/in.wav", "--out", f"{d}/out", "--no-video"])
    assert rc == 2 and "needs at least two" in err, err


def test_sim_width_100000_is_refused_before_rendering() -> None:
    """``sim --width 100000`` used to reach the renderer and ffmpeg (internal error)."""
    with case_folder({"m.csv": valid_motion_csv()}) as d:
        rc, err = invoke(["sim", f"{d}/m.csv", "--out", f"{d}/out", "--width", "100000"])
    assert rc == 2 and "at most 4096" in err and "ffmpeg" not in err, err


def test_flag_equals_double_dash_is_one_line_exit_2() -> None:
    """``scan --port x --baud=--``: Python 3.11's argparse passed [] on (a TypeError later)."""
    rc, err = invoke(["scan", "--port", "x", "--baud=--"])
    assert rc == 2 and "expected a value, got '--'" in err, err


@pytest.mark.parametrize("argv", [
    ["calibrate", "--port", "x", "--profile", str(PROFILE), "--min-span-deg", "nan"],
    ["calibrate", "--port", "x", "--profile", str(PROFILE), "--margin-deg", "inf"],
    ["calibrate", "--port", "x", "--profile", str(PROFILE), "--baud", "7"],
    ["scan", "--port", "x", "--baud", "0"],
    ["servo", "--port", "x", "--baud", "-1", "info"],
])
def test_servo_commands_refuse_bad_numbers_before_the_port(argv: list[str]) -> None:
    """NaN/inf margins passed ``x <= 0`` checks; a bad baud reached the port (exit 1)."""
    rc, err = invoke(argv)
    assert rc == 2 and "error:" in err, err


def test_calibrate_out_folder_is_refused_before_the_head_moves(tmp_path: Path) -> None:
    """``calibrate --out FOLDER`` is refused before connecting (the port does not exist)."""
    rc, err = invoke(["calibrate", "--non-interactive", "--port", str(tmp_path / "none"),
                      "--profile", str(PROFILE), "--out", str(tmp_path)])
    assert rc == 2 and "is a folder" in err, err


def test_calibrate_full_disk_is_a_runtime_failure_naming_the_file(tmp_path, monkeypatch) -> None:
    """A full disk while writing the calibrated profile: exit 1 naming it, not internal."""
    import errno

    from headsync.firmware_bridge import calibration, driver

    class FakeHead:
        def __init__(self, profile, _mapping, port):
            self.joints = [type("Joint", (), {"name": n})() for n in ("pan", "tilt", "roll")]
            self.bus = type("Bus", (), {"close": lambda self: None})()
            self.reads = iter([0.0] * 3 + [-1.0, 1.0] * 3)

        def connect(self):
            pass

        def prepare_limp(self):
            pass

        def read_reported(self, joint):
            return next(self.reads)

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(driver, "DynamixelHead", FakeHead)
    monkeypatch.setattr(calibration, "write_text_atomically", full_disk)
    out = tmp_path / "mine.toml"
    rc, err = invoke(["calibrate", "--non-interactive", "--port", "fake", "--profile",
                      str(PROFILE), "--out", str(out)], stdin="\n" * 7)
    lines = [ln for ln in err.splitlines() if ln.startswith("headsync")]
    assert rc == 1 and str(out) in lines[-1] and "No space left" in lines[-1], err
    assert "internal error" not in err


def test_telemetry_whose_metadata_is_not_an_object_is_bad_input() -> None:
    """A metadata line ``[1, 2]`` or a text ``lookahead_ms`` used to raise in the plot title."""
    header = ",".join(COLUMNS)
    row = ",".join("run" if c == "phase" else "0" for c in COLUMNS)
    with case_folder({"a.csv": f"{MAGIC}[1, 2]\n{header}\n{row}\n".encode()}) as d:
        rc, err = invoke(["telemetry", "plot", f"{d}/a.csv", "--out", f"{d}/a.png"])
    assert rc == 2 and "JSON object" in err, err
    meta = json.dumps({"lookahead_ms": "fast", "mode": None})
    with case_folder({"b.csv": f"{MAGIC}{meta}\n{header}\n{row}\n{row}\n".encode()}) as d:
        rc, err = invoke(["telemetry", "plot", f"{d}/b.csv", "--out", f"{d}/b.png"])
    assert rc == 0, err
