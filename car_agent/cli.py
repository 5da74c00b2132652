"""`drivelab car`: run the car agent (simulated or Donkey hardware) against a drivelab server.

Only the standard library is imported at module level; the agent, backends and onnxruntime load when the
command runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import sys
import threading
from typing import Any

log = logging.getLogger("car_agent.cli")

MODES = ("user", "teacher", "pilot_steering", "pilot")


def add_commands(subparsers: Any) -> None:
    """Add `car` to the drivelab command."""
    p = subparsers.add_parser(
        "car",
        help="run a car agent (simulated or Donkey hardware) connected to a drivelab server",
        description=(
            "Run the car agent: camera -> pilot -> actuators at --hz, streaming every frame to the server "
            "and taking its commands. The car stops by itself when the server's heartbeat is missing for "
            "--heartbeat-timeout seconds and stays stopped until the operator re-arms it."
        ),
    )
    p.add_argument("--server", required=True, help="server base URL, e.g. http://127.0.0.1:8000")
    p.add_argument(
        "--token",
        default=os.environ.get("DRIVELAB_CAR_TOKEN"),
        help="this car's token (shown by the server; default: $DRIVELAB_CAR_TOKEN)",
    )
    p.add_argument(
        "--backend", choices=["sim", "donkey"], default="sim", help="simulated car or Donkey hardware"
    )
    p.add_argument("--car-id", default=None, help="car id (default: sim-1 for sim, the host name for donkey)")
    p.add_argument("--hz", type=float, default=20.0, help="drive loop rate in Hz (default 20)")
    p.add_argument(
        "--mode", choices=MODES, default=None, help="start mode (default: teacher for sim, else user)"
    )
    p.add_argument(
        "--throttle",
        type=float,
        default=0.3,
        help="operator's constant throttle (pilot_steering, and teacher mode at --teacher-throttle constant)",
    )
    p.add_argument(
        "--max-throttle",
        type=float,
        default=1.0,
        help="the car's cap on |throttle| at actuation, in every mode (default 1.0; docs/speed.md)",
    )
    arm = p.add_mutually_exclusive_group()
    arm.add_argument(
        "--arm",
        dest="arm",
        action="store_true",
        default=None,
        help="arm once the link is up (default for sim)",
    )
    arm.add_argument(
        "--no-arm", dest="arm", action="store_false", help="wait for the operator to arm (default for donkey)"
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=0.5,
        help="seconds without a server heartbeat before the car stops (default 0.5)",
    )
    p.add_argument("--model", default=None, help="model artifact folder or .zip to load at start")
    p.add_argument(
        "--jpeg-quality", type=int, default=90, help="JPEG quality of streamed frames (default 90)"
    )
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames (testing)")
    sim = p.add_argument_group("simulated car (--backend sim)")
    p.add_argument(
        "--track",
        default=None,
        help="sim: built-in track name or track JSON file (default tartu17); a real car: the track's name, "
        "recorded with its sessions",
    )
    sim.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    sim.add_argument(
        "--speed", default="fast", help="teacher speed plan: a regime name or m/s (default fast)"
    )
    sim.add_argument(
        "--teacher-throttle",
        choices=["speed_plan", "constant"],
        default="speed_plan",
        help="teacher mode's throttle: its speed plan (--speed), or the constant --throttle (the paper's "
        "setup, where lap times drift as the battery drains); default speed_plan",
    )
    sim.add_argument(
        "--time-scale",
        type=float,
        default=1.0,
        help="run the simulated world up to K times faster than the wall clock (tests, demos; default 1). "
        "Heartbeats and the watchdog stay on wall time",
    )
    donkey = p.add_argument_group("Donkey car (--backend donkey)")
    donkey.add_argument(
        "--donkey-config",
        default="donkey.toml",
        help="calibration and camera settings TOML (default donkey.toml)",
    )
    laps = p.add_argument_group("start-line detector (docs/lap-detector.md)")
    laps.add_argument(
        "--lap-detector",
        action="store_true",
        help="find the coloured start tape in the camera frames and send lap events (source detector)",
    )
    laps.add_argument(
        "--lap-detector-config",
        default=None,
        metavar="FILE",
        help="detector settings TOML: tape colour, image region, row calibration (implies --lap-detector; "
        "default: the simulated car's camera)",
    )
    p.add_argument("--json", action="store_true", help="print the drive-loop figures as JSON at exit")
    p.set_defaults(func=run_car)


def run_car(args: argparse.Namespace) -> int:
    """Build and run the agent until SIGINT/SIGTERM (or --max-frames); returns an exit code."""
    from car_agent.agent import AgentConfig, CarAgent
    from car_agent.drive import DriveLoopError
    from car_agent.link import LinkConfig, LinkError, car_ws_url
    from car_agent.pilots.modes import ModePilotError
    from car_agent.pilots.onnx import ModelLoadError, load_model_dir
    from drivelab.core.types import CarBackend, Clock, Pilot
    from drivelab.core.wire import Mode

    if not args.token:
        print("drivelab car: --token (or $DRIVELAB_CAR_TOKEN) is required", file=sys.stderr)
        return 2
    try:
        car_ws_url(args.server, args.token)
    except LinkError as exc:
        print(f"drivelab car: {exc}", file=sys.stderr)
        return 2
    is_sim = args.backend == "sim"
    try:
        lap_detector = _lap_detector(args, is_sim)
    except ValueError as exc:  # DetectorError: the file and the field
        print(f"drivelab car: lap detector: {exc}", file=sys.stderr)
        return 2
    if not is_sim and args.time_scale != 1.0:
        print("drivelab car: --time-scale is for the simulated car only", file=sys.stderr)
        return 2
    teacher: Pilot | None = None
    clock: Clock | None = None
    backend: CarBackend
    try:
        if is_sim:
            from drivelab.sim import SimConfig, SimError, make_sim

            try:
                args.track = args.track or "tartu17"
                car = make_sim(
                    SimConfig(track=args.track, seed=args.seed),
                    realtime=True,
                    speed=args.speed,
                    time_scale=args.time_scale,
                )
            except (SimError, ValueError) as exc:
                print(f"drivelab car: simulator: {exc}", file=sys.stderr)
                return 2
            backend, clock, teacher = car.backend, car.clock, car.teacher
        else:
            from car_agent.backends.donkey import DonkeyError, open_donkey

            try:
                backend = open_donkey(args.donkey_config)
            except DonkeyError as exc:
                print(f"drivelab car: donkey: {exc}", file=sys.stderr)
                return 2
        mode: Mode = args.mode or ("teacher" if is_sim else "user")  # argparse checked the choices
        config = AgentConfig(
            car_id=args.car_id or ("sim-1" if is_sim else socket.gethostname().split(".")[0]),
            backend=args.backend,
            hz=args.hz,
            # a pilot mode needs the model: start in user mode, load --model, then switch (below)
            mode="user" if mode in ("pilot_steering", "pilot") else mode,
            throttle=args.throttle,
            max_throttle=args.max_throttle,
            teacher_throttle=args.teacher_throttle,
            armed_at_start=is_sim if args.arm is None else args.arm,
            heartbeat_timeout_s=args.heartbeat_timeout,
            jpeg_quality=args.jpeg_quality,
            track=args.track,
        )
        agent = CarAgent(
            config,
            backend,
            LinkConfig(
                server=args.server, token=args.token, dead_after_s=max(2.0, 4 * args.heartbeat_timeout)
            ),
            teacher=teacher,
            label_from_teacher=is_sim,
            clock=clock,
            lap_detector=lap_detector,
        )
        if args.model:
            agent.pilot.swap_model(load_model_dir(args.model))
        agent.pilot.set_mode(mode)  # ModePilotError for a pilot mode without --model
    except (ValueError, ModelLoadError, ModePilotError) as exc:
        print(f"drivelab car: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    log.info("car %s (%s, boot %s) -> %s", config.car_id, args.backend, agent.boot_id, args.server)
    try:
        stats = agent.run(stop, max_frames=args.max_frames)
    except DriveLoopError as exc:
        print(f"drivelab car: stopped: {exc}", file=sys.stderr)
        return 1
    summary = {
        **stats.summary(),
        "spool": vars(agent.spool.stats()),
        "link_connects": agent.link.stats.connects,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        log.info("drive loop: %s", summary)
    return 0


def _lap_detector(args: argparse.Namespace, is_sim: bool) -> Any:
    """The start-line detector asked for by --lap-detector / --lap-detector-config, or None."""
    if not (args.lap_detector or args.lap_detector_config):
        return None
    from car_agent.detector import LapDetector, LapDetectorConfig, load_detector_config

    if args.lap_detector_config:
        return LapDetector(load_detector_config(args.lap_detector_config))
    if not is_sim:
        log.warning(
            "lap detector without --lap-detector-config: using the simulated camera's colour and row "
            "calibration; calibrate it for this car (docs/lap-detector.md)"
        )
    return LapDetector(LapDetectorConfig())
