"""The MuJoCo head: physics without rendering (x real time), headless rendering at 640 x 480
(frames/s), and the wall time of ``make sim`` on the shipped sample (after set-up)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from headsync.controller.config import load_config
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.bench.timing import median_seconds
from tests.helpers import REPO_ROOT, head_motion

PROFILE = REPO_ROOT / "config/robots/xl430_head.toml"
SAMPLE = REPO_ROOT / "sim/assets/sample_speech.wav"


def _physics_rows() -> list[dict]:
    from headsync.sim.backend import MujocoHead

    config, profile = load_config(), load_profile(PROFILE)
    seconds = 20.0
    targets = head_motion(seconds)[:, [1, 0, 2]]  # yaw, pitch, roll -> pan, tilt, roll

    def drive() -> None:
        head = MujocoHead(profile, config)
        head.start()
        for target in targets:
            head.write_targets(target)
        head.stop()

    t = median_seconds(drive, repeats=5)
    rows = [{"group": "sim", "name": "physics, in-process head (2 ms steps, 100 Hz ticks)",
             "value": seconds / t, "unit": "x real time", "target": ">= 50",
             "ok": seconds / t >= 50, "detail": f"median of 5 runs of {seconds:.0f} s"}]

    from headsync.sim.servo_physics import MujocoServoPhysics

    def bus_physics() -> None:
        # what the virtual bus does on every goal write: set three goals, step to "now"
        physics = MujocoServoPhysics(profile)
        for i in range(3):
            physics.set_torque(i, True)
        for target in targets:
            for i in range(3):
                physics.set_goal(i, float(target[i]))
            physics.step(0.01)

    t_bus = median_seconds(bus_physics, repeats=5)
    rows.append({"group": "sim", "name": "physics behind the virtual bus (MujocoServoPhysics)",
                 "value": seconds / t_bus, "unit": "x real time", "target": ">= 50",
                 "ok": seconds / t_bus >= 50,
                 "detail": f"{1e6 * t_bus / len(targets):.0f} us per 10 ms step incl. 3 goals"})
    return rows


def _render_rows() -> list[dict]:
    from headsync import sim
    from headsync.sim.head_model import joint_ids, load_model
    from headsync.sim.render import HeadRenderer

    model = load_model(load_profile(PROFILE))
    qadr = joint_ids(model)[0]
    n = 100
    poses = np.zeros((n, model.nq))
    poses[:, qadr] = head_motion(n / 100.0 * 5, fs=20.0)[:n][:, [1, 0, 2]]
    rows = []
    with HeadRenderer(model, 640, 480, "three_quarter") as renderer:
        def render_all() -> None:
            for q in poses:
                renderer.render_pose(q)

        t = median_seconds(render_all, repeats=5)
    fps = n / t
    rows.append({"group": "sim", "name": f"render 640x480 headless ({sim.GL_BACKEND})",
                 "value": fps, "unit": "frames/s", "target": ">= 30", "ok": fps >= 30,
                 "detail": f"median of 5 runs of {n} frames, three_quarter camera"})
    return rows


def _make_sim_rows() -> list[dict]:
    config = load_config()
    missing = [p for pair in (config.models.paper, config.models.low_latency)
               for p in (resolve_path(pair.regressor), resolve_path(pair.postfilter))
               if not p.is_file()]
    if missing:
        return [{"group": "sim", "name": "make sim (shipped sample)", "value": None,
                 "unit": "s", "target": "<= 90", "ok": False,
                 "detail": f"not run: {missing[0]} missing (make train)"}]
    headsync = Path(sys.executable).with_name("headsync")
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        proc = subprocess.run([str(headsync), "sim", str(SAMPLE), "--out", out],
                              capture_output=True, text=True, cwd=REPO_ROOT,
                              env={**os.environ}, check=False)
        wall = time.perf_counter() - t0
    ok = proc.returncode == 0 and wall <= 90
    return [{"group": "sim", "name": "make sim (headsync sim sim/assets/sample_speech.wav)",
             "value": wall, "unit": "s", "target": "<= 90", "ok": ok,
             "detail": "one run, 17.6 s of speech, 640x480 at 50 fps, H.264 + AAC"
             + ("" if proc.returncode == 0 else f"; exit {proc.returncode}: "
                f"{proc.stderr.strip().splitlines()[-1:]}")}]


def run() -> list[dict]:
    return _physics_rows() + _render_rows() + _make_sim_rows()


if __name__ == "__main__":
    for row in run():
        print(row)
