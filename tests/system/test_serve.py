"""``headsync serve`` end to end: a real server process on the dry-run head, the real client.

Each server is ``headsync serve --backend dry-run --listen-port 0`` in its own process (low
latency mode, a short start-up ramp), read through what a user has: the ws:// line it
prints, the events the client receives, its telemetry CSV and the dry-run record of every
target sent to the head.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from headsync.client import HeadsyncClient, HeadsyncError
from headsync.controller.telemetry import read_telemetry
from tests.conftest import require_executable
from tests.helpers import REPO_ROOT, serve_url

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

SPEECH = REPO_ROOT / "sim" / "assets" / "sample_speech.wav"
HEADSYNC = [sys.executable, "-m", "headsync.controller.cli"]
TOKEN = "fuzz-token-1"
MAX_STALL_S = 0.1  # the head held still for 10 ticks


def speech(seconds: float, start_s: float = 0.5) -> np.ndarray:
    x, sr = sf.read(SPEECH, dtype="int16")
    assert sr == 16000
    return x[int(start_s * sr):int((start_s + seconds) * sr)]


class Server:
    """A ``headsync serve`` process: its URL, files, and how it ended."""

    def __init__(self, tmp: Path, *extra: str, config: str = "",
                 env: dict[str, str] | None = None) -> None:
        self.tmp = tmp
        tmp.mkdir(parents=True, exist_ok=True)
        self.config = tmp / "serve.toml"
        self.config.write_text("[runtime]\nramp_s = 0.3\n" + config)
        self.telemetry = tmp / "telemetry.csv"
        self.record = tmp / "targets.csv"
        self.summary = tmp / "summary.json"
        self.stderr_path = tmp / "stderr.txt"
        self._stderr = self.stderr_path.open("w")
        self.proc = subprocess.Popen(
            [*HEADSYNC, "serve", "--backend", "dry-run", "--mode", "low-latency",
             "--listen-port", "0", "--quiet", "--config", str(self.config),
             "--port", str(self.record), "--telemetry", str(self.telemetry),
             "--summary-json", str(self.summary), *extra],
            stdout=subprocess.PIPE, stderr=self._stderr, text=True, cwd=tmp,
            env={**_env_without_token(), **(env or {})})
        self.url = self._wait_url()
        self.t_started = time.monotonic()
        self.stdout_tail = ""

    def _wait_url(self) -> str:
        url = serve_url(self.proc)
        if url is None:
            self.proc.kill()
            raise AssertionError(f"no ws:// line; stderr: {self.stderr_path.read_text()}")
        return url

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        assert self.proc.stdout is not None
        self.stdout_tail = self.proc.stdout.read()
        self._stderr.close()
        return rc


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # Without the gesture sampler's sway the head is nearly still with no speech (the
    # mapper's slow idle motion only), so a return to idle is plain to see.
    # The widest jitter allowance (10 ms): a chunk from this test process, which shares the
    # 2 cores with the server, may come that late and its frames still be on time.
    srv = Server(tmp_path_factory.mktemp("serve"), "--jitter-ms", "10",
                 config="[gestures]\nenabled = false\n")
    yield srv
    srv.stop()


def _env_without_token() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "HEADSYNC_SERVE_TOKEN"}


def utterance_events(client: HeadsyncClient, timeout: float = 20.0) -> tuple[dict, list[dict]]:
    events: list[dict] = []
    done = client.wait_done(timeout=timeout, into=events)
    motion = [e for e in events if e["type"] == "motion" and e["utterance"] == done["utterance"]]
    return done, motion


def test_a_streamed_wav_gets_one_motion_event_per_frame(server):
    audio = speech(2.0)
    with HeadsyncClient(server.url, sample_rate=16000) as client:
        assert client.session["lookahead_ms"] == pytest.approx(82.5)
        client.stream_pcm(audio, chunk_ms=20)
        done, motion = utterance_events(client)
    assert done["samples"] == len(audio), done
    # A frame per 10 ms of the utterance (centres 160 samples apart), each written or dropped
    # (a late chunk puts a gap of silence into the utterance, and with it a frame for each
    # 10 ms the gap adds: none for a gap shorter than a frame).
    expected = len(audio) // 160
    if done["underruns"] == 0:
        assert done["frames"] + done["dropped"] == expected, done
    else:
        assert done["frames"] + done["dropped"] >= expected, done
    assert len(motion) == done["frames"] > 0.9 * expected, done
    frames = [e["frame"] for e in motion]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    # It is the speech that moved the head: speech-level energy, a moving head, the chunks'
    # sequence numbers and times echoed, latency as the session promised.
    assert np.median([e["energy_db"] for e in motion]) > -60
    pan = np.array([e["pan"] for e in motion])
    assert np.ptp(pan) > 1e-3
    # (A frame in a gap of silence has no chunk to echo.)
    echoed = [e for e in motion if e["seq"] is not None]
    assert len(echoed) == len(motion) if done["underruns"] == 0 else \
        len(echoed) > 0.9 * expected, done
    seqs = [e["seq"] for e in echoed]
    assert seqs == sorted(seqs) and seqs[0] == 0 and seqs[-1] >= len(audio) // 320 - 3, seqs
    assert all(e["t_client"] is not None and e["t"] > e["t_client"] for e in echoed)
    lat = np.array([e["latency_ms"] for e in motion])
    # After a late tick the frame nearest to the time is shown, up to half a tick early; the
    # one it passed over is counted as dropped.
    early_ms = 1.0 + (5.0 if done["dropped"] else 0.0)
    assert lat.min() >= client.session["command_delay_ms"] - early_ms, (lat.min(), done)


def test_the_dashboard_shows_a_served_session(tmp_path):
    import json
    import re
    import urllib.request

    srv = Server(tmp_path, "--dashboard", "127.0.0.1:0")
    try:
        url = None
        deadline = time.monotonic() + 20
        while url is None and time.monotonic() < deadline:
            found = re.search(r"dashboard: (http://\S+)", srv.stderr_path.read_text())
            url = found.group(1) if found else None
            time.sleep(0.1)
        assert url, srv.stderr_path.read_text()
        with HeadsyncClient(srv.url, sample_rate=16000) as client:
            client.stream_pcm(speech(1.0), chunk_ms=20)
            done, _ = utterance_events(client)
        with urllib.request.urlopen(url.rstrip("/") + "/status.json", timeout=10) as reply:
            status = json.loads(reply.read())
        assert status["status"]["state"] == "streaming", status
        assert status["status"]["frames"] >= done["frames"] > 0, status
    finally:
        assert srv.stop() == 0
    assert "Traceback" not in srv.stderr_path.read_text()


def test_of_eight_clients_connecting_at_once_exactly_one_gets_the_session(server):
    barrier = threading.Barrier(8)
    results: list[str] = []
    lock = threading.Lock()

    def one(i: int) -> None:
        client = HeadsyncClient(server.url, name=f"c{i}")
        barrier.wait()
        try:
            client.connect()
            outcome = "session"
            time.sleep(1.0)  # hold it while the others are refused
        except HeadsyncError as exc:
            outcome = exc.code
        finally:
            client.close()
        with lock:
            results.append(outcome)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(results) == ["busy"] * 7 + ["session"]


def test_a_client_leaving_mid_utterance_brings_the_head_back_to_idle(server):
    # The head settles from neutral into its no-speech motion in the first seconds of a run.
    time.sleep(max(0.0, server.t_started + 4.0 - time.monotonic()))
    client = HeadsyncClient(server.url)
    client.connect()
    t_conn = time.monotonic()
    time.sleep(2.0)  # a session without audio: the head's no-speech motion
    t_send = time.monotonic()
    client.stream_pcm(speech(5.0), chunk_ms=100, realtime=False, end=False)  # 5 s at once
    time.sleep(1.0)
    t_left = time.monotonic()
    client.close()
    time.sleep(2.5)  # telemetry reaches the file at least once a second
    tel = read_telemetry(server.telemetry)
    run = tel["phase"] == "run"
    t_cap, energy, t = tel["t_capture"][run], tel["energy"][run], tel["t"][run]
    target = tel.triple("target")[run]
    floor = float(energy.min())  # all-zero audio
    during = (t_cap > t_send + 0.1) & (t_cap < t_left)
    # (frames centred 50 ms after the client left: a frame's window reaches 12.5 ms back, the
    # source hands audio over up to a block ahead of the clock, and the server notices the
    # close a few ms after the client made it)
    after = t_cap > t_left + 0.05
    assert np.median(energy[during]) > floor + 20  # it was speaking
    assert after.sum() > 100
    # The unplayed 4 s were dropped at once: silence from the moment the client left (the
    # input's DC blocker rings down from the cut, below the speech level at once, in 0.4 s).
    assert np.all(energy[after] < -40)
    np.testing.assert_allclose(energy[t_cap > t_left + 0.4], floor, atol=1e-3)
    # And the head is back to its no-speech motion within 2 s (by write time): as slow as
    # with no audio, much slower than while speaking.
    speed = np.linalg.norm(np.diff(target, axis=0), axis=1) * 100  # rad/s

    def rms_speed(lo: float, hi: float) -> float:
        mask = (t > lo) & (t < hi)
        return float(np.sqrt(np.mean(speed[mask[1:] & mask[:-1]] ** 2)))

    idle = rms_speed(t_conn + 0.3, t_send)
    talking = rms_speed(t_send + 0.3, t_left)
    settled = rms_speed(t_left + 1.0, t_left + 2.0)
    print(f"rms speed idle {idle:.4f} talking {talking:.4f} settled {settled:.4f} rad/s")
    assert talking > 3 * idle
    assert settled <= 1.5 * idle + 0.01


# Wrong values for each field of each message type: a fuzzed object built from them is
# always invalid (a valid one, say a text to speak, would rightly move the head).
WRONG = {
    "audio": {"seq": [-1, "7", 1.5, True, None, []], "t": ["now", True, [], {}],
              "samples": [0, -3, "160", 2.5]},
    "text": {"text": ["", 5, None, [], "   "], "voice": ["../x", 5, "", "a b"]},
    "hello": {"sample_rate": [1, "16000", None, 16000.5, 10**9], "format": ["mp3", 1, None],
              "token": [5, [], {}]},
    "dance": {"seq": [1], "text": ["hi"]},
}


def _fuzz_messages(rng: np.random.Generator, n: int) -> list[tuple[str, object]]:
    """(phase, message): phase "pre" before any hello, "post" inside a session. Every message
    is invalid by construction."""
    junk_json = ['{"type": "hello"', "null", "[]", "42", '"audio"', "{}", '{"type": null}',
                 '{"type": "end", "x": 1}', '{"type": "audio", "t": NaN}',
                 '{"type": "hello", "sample_rate": 16000, "format": "s16le", "token": "nope"}',
                 "\x00\x01", "{" * 5000, '{"type": "text", "text": "' + "a" * 3000 + '"}']
    out: list[tuple[str, object]] = []
    for _ in range(n):
        phase = "pre" if rng.random() < 0.4 else "post"
        kind = int(rng.integers(0, 7))
        msg: object
        if kind == 0:
            msg = junk_json[int(rng.integers(len(junk_json)))]
        elif kind == 1:  # random printable text
            msg = "".join(chr(c) for c in rng.integers(32, 127, int(rng.integers(1, 200))))
        elif kind == 2:  # a message type with wrongly typed fields
            kind_name = list(WRONG)[int(rng.integers(len(WRONG)))]
            keys = list(WRONG[kind_name])
            chosen = rng.choice(len(keys), size=int(rng.integers(1, len(keys) + 1)),
                                replace=False)
            fields: dict[str, object] = {"type": kind_name}
            for i in chosen:
                values = WRONG[kind_name][keys[int(i)]]
                fields[keys[int(i)]] = values[int(rng.integers(len(values)))]
            msg = json.dumps(fields)
        elif kind == 3:  # binary of odd length: never whole s16 samples
            msg = rng.integers(0, 256, int(rng.integers(0, 400)) * 2 + 1).astype(
                np.uint8).tobytes()
        elif kind == 4:  # a header announcing another length than the frame has
            k = int(rng.integers(1, 200))
            msg = [json.dumps({"type": "audio", "samples": k + 1}), b"\x00\x00" * k]
        elif kind == 5:  # huge frames: over the chunk limit, or over the WebSocket limit
            msg = b"\x01\x00" * (16000 * 5 + 2) if rng.random() < 0.8 else b"\x00" * (5 << 20)
        else:  # an audio header followed by text instead of its frame
            msg = [json.dumps({"type": "audio", "seq": 1}), '{"type": "status"}']
        out.append((phase, msg))
    return out


def _connect(url: str):
    from websockets.sync.client import connect

    return connect(url, proxy=None, max_size=None, compression=None).__enter__()


def _open_session(url: str, hello: str):
    """A session connection; retried while the previous connection's session is released."""
    deadline = time.monotonic() + 10
    while True:
        ws = _connect(url)
        ws.send(hello)
        first = json.loads(ws.recv(timeout=10))
        if first["type"] == "session":
            return ws
        ws.close()
        assert first.get("code") == "busy" and time.monotonic() < deadline, first
        time.sleep(0.05)


def test_fuzzed_messages_never_move_the_head_and_sigterm_leaves_it_at_neutral(tmp_path):
    from websockets.exceptions import ConnectionClosed

    srv = Server(tmp_path, "--token", TOKEN)
    try:
        rng = np.random.default_rng(13)
        messages = _fuzz_messages(rng, 1000)
        hello = json.dumps({"type": "hello", "sample_rate": 16000, "format": "s16le",
                            "token": TOKEN})
        sent = errors = closes = 0
        codes: dict[str, int] = {}
        ws = None
        in_session = False
        t_fuzz = time.monotonic()
        for phase, msg in messages:
            if ws is None or (phase == "pre") == in_session:
                if ws is not None:
                    ws.close()
                in_session = phase == "post"
                ws = _open_session(srv.url, hello) if in_session else _connect(srv.url)
            parts = msg if isinstance(msg, list) else [msg]
            try:
                for part in parts:
                    ws.send(part)
                    sent += 1
                # Every bad message gets an error event (the WebSocket layer closes the
                # connection instead on a frame beyond its size limit).
                deadline = time.monotonic() + 5.0
                while True:  # (motion and status events come meanwhile in a session)
                    try:
                        event = json.loads(ws.recv(timeout=max(0.0, deadline -
                                                               time.monotonic())))
                    except TimeoutError:
                        pytest.fail(f"no error event for {phase} message {str(msg)[:80]}")
                    if event["type"] == "error":
                        errors += 1
                        codes[event["code"]] = codes.get(event["code"], 0) + 1
                        break
            except ConnectionClosed:
                closes += 1
                ws = None
        if ws is not None:
            ws.close()
        t_fuzzed = time.monotonic()
        assert sent >= 1000
        assert errors + closes >= 1000 - 5
        assert {"bad_json", "bad_message", "unknown_type", "not_ready", "bad_size",
                "too_large", "expected_binary", "bad_token"} <= set(codes)
        assert srv.proc.poll() is None  # no crash

        # A wrong token is refused and the connection closed.
        with pytest.raises(HeadsyncError) as info:
            HeadsyncClient(srv.url, token="wrong").connect()
        assert info.value.code == "bad_token"
        # Afterwards a good session still works.
        time.sleep(max(0.0, t_fuzzed + 0.5 - time.monotonic()))  # silence after the fuzzing
        t_good = time.monotonic()
        with HeadsyncClient(srv.url, token=TOKEN) as client:
            client.stream_pcm(speech(0.5), chunk_ms=20)
            done, motion = utterance_events(client)
        assert done["frames"] > 30 and len(motion) == done["frames"]
    finally:
        rc = srv.stop(signal.SIGTERM)
    assert rc == 0, srv.stderr_path.read_text()[-2000:]

    # Until the good session, the head did exactly what it does with no client at all:
    # frame for frame, the targets of the pipeline on silence (up to the frames whose
    # look-ahead, 82.5 ms, reaches the good session's speech).
    tel = read_telemetry(srv.telemetry)
    run = (tel["phase"] == "run") & (tel["t_capture"] < t_good - 0.1)
    frames = tel["frame"][run]
    t_cap = tel["t_capture"][run]
    # The control loop kept the head going through the flood: frames written before, during
    # and after it, never a stall a viewer would see. How many frames the flood costs (it
    # shares the 2 cores with the server, up to a tenth of them late on a busy machine: the
    # head holds its pose a tick longer, it does not move) is timing, not what this checks.
    assert t_cap.min() < t_fuzz and t_cap.max() > t_fuzzed + 0.2
    assert np.all(np.diff(frames) >= 1)
    assert np.diff(tel["t"][run]).max() < MAX_STALL_S, "the control loop stalled in the flood"
    baseline = _silence_targets(srv.config, int(frames.max()) + 1)
    np.testing.assert_allclose(tel.triple("target")[run], baseline[frames], atol=1e-6)

    # SIGTERM: ramped to neutral, stopped, telemetry and summary on disk.
    assert tel.summary is not None and tel.summary["stopped_by"] == "SIGTERM"
    assert tel["phase"][-1] == "ramp_out"
    summary = json.loads(srv.summary.read_text())
    assert summary["stopped_by"] == "SIGTERM"
    record = [line.split(",") for line in srv.record.read_text().splitlines()[1:]]
    writes = [r for r in record if r[1] == "write"]
    assert record[-1][1] == "torque_off"  # the profile's shutdown, after the last write
    np.testing.assert_allclose([float(v) for v in writes[-1][2:]], _neutral(), atol=1e-6)


def _silence_targets(config: Path, n_frames: int) -> np.ndarray:
    """The targets the pipeline gives on silence, frame by frame (what a head with no client
    is sent), from the same config, mode and profile as the server."""
    from headsync.controller.config import load_config
    from headsync.controller.pipeline import build_pipeline
    from headsync.core.profile import load_profile
    from headsync.core.resources import resolve_path

    cfg = load_config(str(config), {"mode": "low-latency"})
    pipe = build_pipeline(cfg, "low-latency", profile=load_profile(
        resolve_path(cfg.runtime.profile)))
    out = []
    got = 0
    while got < n_frames:
        frames = pipe.push(np.zeros(80, np.float32), None)
        out.append(frames.targets)
        got += len(frames)
    return np.concatenate(out)[:n_frames]


def _neutral() -> list[float]:
    from headsync.controller.config import load_config
    from headsync.core.head import JOINT_ORDER
    from headsync.core.profile import load_profile
    from headsync.core.resources import resolve_path

    profile = load_profile(resolve_path(load_config(None).runtime.profile))
    return [profile.joint(j).neutral_rad for j in JOINT_ORDER]


@pytest.mark.parametrize(("flags", "names"), [
    (["--host", "0.0.0.0"], "--allow-remote and --token"),
    (["--host", "192.168.1.20", "--allow-remote"], "--token"),
    (["--host", "0.0.0.0", "--token", "t"], "--allow-remote"),
    (["--listen-port", "70000"], "--listen-port 70000"),
    (["--jitter-ms", "0.5"], "--jitter-ms 0.5"),
])
def test_unsafe_or_bad_addresses_are_refused_in_one_line(flags, names):
    proc = subprocess.run([*HEADSYNC, "serve", "--backend", "dry-run", *flags],
                          capture_output=True, text=True, timeout=60, env=_env_without_token())
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and "Traceback" not in proc.stderr
    assert "listening" not in proc.stdout


def test_a_token_from_the_environment_is_required_and_not_in_the_process_list(tmp_path):
    srv = Server(tmp_path, env={"HEADSYNC_SERVE_TOKEN": TOKEN})
    try:
        assert TOKEN.encode() not in Path(f"/proc/{srv.proc.pid}/cmdline").read_bytes()
        with pytest.raises(HeadsyncError) as info:
            HeadsyncClient(srv.url).connect()
        assert info.value.code == "bad_token"
        with HeadsyncClient(srv.url, token=TOKEN) as client:
            assert client.session["lookahead_ms"] == pytest.approx(82.5)
    finally:
        rc = srv.stop()
    assert rc == 0, srv.stderr_path.read_text()[-2000:]


def test_a_taken_port_is_refused_before_the_head_moves(tmp_path):
    record = tmp_path / "targets.csv"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run([*HEADSYNC, "serve", "--backend", "dry-run", "--listen-port",
                               str(port), "--port", str(record), "--quiet"],
                              capture_output=True, text=True, timeout=60,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 2, proc.stderr
    assert f"--listen-port {port}: cannot listen there" in proc.stderr.strip().splitlines()[-1]
    assert not record.exists() or "write" not in record.read_text()


def test_text_is_spoken_by_espeak_and_moves_the_head(server):
    require_executable("espeak-ng")
    with HeadsyncClient(server.url) as client:
        client.say("Hello there, how are you today?")
        done, motion = utterance_events(client)
        assert done["frames"] > 100 and len(motion) == done["frames"]
        assert np.median([e["energy_db"] for e in motion]) > -60
        client.say("hi", voice="xx-no-such-voice")
        err = client.wait_for("error", timeout=20)
    assert err["code"] == "tts_failed" and "voice" in err["message"]


def test_the_worked_example_streams_a_wav(server, tmp_path):
    wav = tmp_path / "speech.wav"
    sf.write(wav, speech(1.0), 16000, subtype="PCM_16")
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "examples" / "stream_wav.py"),
                           str(wav), "--url", server.url, "--chunk-ms", "40"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "done: utterance" in proc.stdout and "frames written" in proc.stdout
    assert proc.stdout.count("sent -> written") >= 5


def test_play_audio_plays_the_session_in_step_with_the_head(tmp_path):
    """``--play-audio``: each click the client streams is heard (on a PulseAudio null sink's
    monitor) at its capture time + the presentation delay, when the head gets there; a
    session that asks for no sound is muted."""
    from headsync.controller.audio.mic import MicSource
    from tests.pulse import clients_of, start_pulse

    pulse = start_pulse(tmp_path / "pulse")
    srv = None
    with clients_of(pulse):
        try:
            # The widest jitter allowance (one block): a chunk the busy test machine sends a
            # few ms late must not open a gap that shifts the rest of the session.
            srv = Server(tmp_path / "serve", "--play-audio", "--jitter-ms", "10")
            n = 2 * 16000
            x = np.zeros(n, np.float32)
            clicks = np.arange(8000, n - 4000, 4000)
            for c in clicks:
                x[c:c + 80] = 0.5 * np.sin(2 * np.pi * 1000 * np.arange(80) / 16000)
            mic = MicSource(block_ms=10)
            rec: list = []
            thread = threading.Thread(target=lambda: rec.extend(mic.blocks()), daemon=True)
            thread.start()
            time.sleep(1.5)  # the recorder's start-up is over
            with HeadsyncClient(srv.url, fmt="f32le") as client:
                delay_s = client.session["presentation_delay_ms"] / 1e3
                assert client.session["play_audio"] is True
                t0 = time.monotonic()
                client.stream_pcm(x, chunk_ms=20)  # chunk k stamped t0 + its offset
                done, motion = utterance_events(client)
                assert done["frames"] == len(motion) > 150
            with HeadsyncClient(srv.url, play_audio=False) as quiet:
                assert quiet.session["play_audio"] is False
                t_quiet = time.monotonic()
                quiet.stream_pcm(x[:16000], chunk_ms=20)
                utterance_events(quiet)
            time.sleep(delay_s + 0.3)
            mic.close()
            thread.join(2)
        finally:
            if srv is not None:
                srv.stop()
            pulse.stop()
    recorded = np.concatenate([b.samples for b in rec])
    times = np.concatenate([b.t_capture + np.arange(b.n) / 16000 for b in rec])
    loud = np.abs(recorded) > 0.1
    onsets = np.nonzero(loud[1:] & ~loud[:-1])[0] + 1
    heard = times[[o for i, o in enumerate(onsets) if i == 0 or o - onsets[i - 1] > 1000]]
    # Capture time on the server = the client's time + the arrival of the first chunk, plus
    # any gap a late chunk opened before it: read off the motion event nearest each click
    # (a frame in a gap has no client time).
    timed = [e for e in motion if e["t_client"] is not None]
    t_client = np.array([e["t_client"] for e in timed])
    shifts = np.array([e["t_capture"] - e["t_client"] for e in timed])
    sent = t0 + clicks / 16000
    due = sent + shifts[np.abs(t_client[None, :] - sent[:, None]).argmin(axis=1)] + delay_s
    loud_heard = heard[heard < t_quiet]
    assert len(loud_heard) == len(clicks), (heard, due)
    err_ms = (loud_heard - due) * 1e3
    # In step: no systematic shift, and no click a viewer would see out of step with the head
    # (audio leading by about 45 ms is noticed). PulseAudio and the server share the 2 cores
    # with this test: one click of five came 12 ms late while the VM lost CPU to its host.
    assert abs(np.median(err_ms)) <= 5.0 and np.max(np.abs(err_ms)) <= 20.0, err_ms
    assert not np.any(heard > t_quiet + 0.1)  # the muted session was not heard
