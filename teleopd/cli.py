"""The ``teleopd`` command line: every verb; the only module that prints (design.md: cli.py).

Exit codes: 0 success; 1 the verb ran and found a problem (bad config, failed check);
2 usage error (bad arguments); 3 a runtime failure (device, recording). Errors are one clear
line plus a hint; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from teleopd import __version__
from teleopd.config import dump_yaml, load_raw, resolve_scenario
from teleopd.errors import ConfigError, TeleopdError

EXIT_OK = 0
EXIT_PROBLEM = 1
EXIT_USAGE = 2
EXIT_RUNTIME = 3


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        action="append",
        default=[],
        type=Path,
        metavar="FILE",
        help="site file overlaying the defaults",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override one key, e.g. --set detector.threshold_n_s=8",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="teleopd", description="Haptic bilateral teleoperation of an aerial manipulator, flight side."
    )
    parser.add_argument("--version", action="version", version=f"teleopd {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")

    p = sub.add_parser("check-config", help="validate a config file and print the resolved config")
    p.add_argument("file", nargs="*", type=Path, help="site files overlaying the defaults, in order")
    _add_config_args(p)

    p = sub.add_parser("sim", help="fly a simulated scenario (virtual time by default) and record it")
    p.add_argument("--scenario", default="plug_pull", help="scenario name in config/scenarios or a path")
    p.add_argument(
        "--mode", choices=["baseline", "proposed"], default=None, help="override the scenario's mode"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="RUN.mcap",
        help="recording (default runs/<scenario>_<mode>.mcap)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the world's noise and the operator")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's)",
    )
    p.add_argument("--realtime", action="store_true", help="run on the wall clock instead of virtual time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_config_args(p)

    p = sub.add_parser("sweep", help="fly a spec's variants over a design of parameters; a results table")
    p.add_argument(
        "spec", type=Path, metavar="SPEC.yaml", help="the sweep spec (config/sweeps/ has examples)"
    )
    p.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="folder of results.csv, spec.yaml ..."
    )
    p.add_argument("--workers", type=int, default=None, metavar="N", help="runs at once (default: the cores)")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="process pool or Ray")
    p.add_argument(
        "--ray-address", default=None, metavar="ADDR", help="Ray cluster (default: start or join a local one)"
    )
    p.add_argument("--resume", action="store_true", help="keep DIR's rows and fly only what is missing")
    p.add_argument(
        "--keep-recordings",
        type=int,
        default=0,
        metavar="K",
        help="record every run and keep the MCAPs of the K worst per variant (default 0: no recordings)",
    )
    p.add_argument("--run-timeout-s", type=float, default=None, metavar="S", help="a run's wall-time limit")
    p.add_argument("--no-progress", action="store_true", help="no progress display")

    p = sub.add_parser("sweep-report", help="each variant's figures over a sweep: table, summary.md, plots")
    p.add_argument("dir", type=Path, metavar="DIR", help="the folder of a `teleopd sweep`")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="where summary.md and PNGs go (DIR)")
    p.add_argument("--json", action="store_true", help="the figures as JSON")

    p = sub.add_parser("run", help="run the daemon in the foreground on the real clock until SIGINT/SIGTERM")
    p.add_argument("--out", type=Path, default=None, metavar="RUN.mcap", help="recording path")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world (sim devices)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop S seconds after the tasks start (the devices opened)",
    )
    p.add_argument(
        "--console-script",
        action="store_true",
        help="rehearsals only: play the config's console.actions (arm, takeoff, offboard, land ...) "
        "through the control socket's command path; never on a vehicle with people near it",
    )
    _add_config_args(p)

    p = sub.add_parser("report", help="the metrics of a recording (the paper's Table III)")
    p.add_argument("run", type=Path, metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument(
        "--recover",
        nargs="?",
        const=True,
        default=None,
        metavar="OUT.mcap",
        help="first rewrite a recording cut short (SIGKILL, power loss) into a complete one "
        "(default: RUN.recovered.mcap)",
    )

    p = sub.add_parser(
        "compare", help="two or more recordings side by side (mode and options) with the paper's figures"
    )
    p.add_argument("a", type=Path, metavar="A.mcap")
    p.add_argument("b", type=Path, metavar="B.mcap")
    p.add_argument("more", type=Path, nargs="*", metavar="C.mcap", help="more recordings")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser(
        "replay", help="re-run a recording's estimators, detector and phase machine (tune offline)"
    )
    p.add_argument("run", type=Path, metavar="RUN.mcap")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a key of the recording's config, e.g. --set detector.threshold_n_s=9",
    )
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("start", help="start the daemon in the background; returns once it is ready")
    p.add_argument("--log", type=Path, default=None, metavar="FILE", help="the daemon's log file")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world (sim devices)")
    _add_config_args(p)

    p = sub.add_parser("stop", help="stop the daemon cleanly; returns once the recording is finished")
    _add_config_args(p)

    p = sub.add_parser("status", help="phase, mode, devices, armed, task rates, recording of the daemon")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    _add_config_args(p)

    p = sub.add_parser("ctl", help="send one command to the daemon (arm, offboard, set_mode, ...)")
    p.add_argument(
        "command",
        metavar="COMMAND",
        help="status | arm | disarm | offboard | hold | land | "
        "kill | set_yaw_rate RAD_S | set_mode baseline|proposed | stop",
    )
    p.add_argument(
        "value", nargs="?", default=None, metavar="VALUE", help="the argument of set_mode/set_yaw_rate"
    )
    p.add_argument("--confirm", action="store_true", help="required by kill (motors off in flight)")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    _add_config_args(p)

    p = sub.add_parser("console", help="the operator console: live status and keys (through the socket)")
    _add_config_args(p)

    p = sub.add_parser("doctor", help="preflight: config, calibration, each device, clock, disk")
    _add_config_args(p)

    p = sub.add_parser("emulate", help="wire-level emulators over one simulated world (rehearsals)")
    p.add_argument(
        "devices",
        nargs="*",
        default=[],
        metavar="DEVICE",
        help="haptic_bus arm_bus autopilot mocap (default: all four)",
    )
    p.add_argument("--scenario", default="plug_pull", help="scenario whose sim section the world uses")
    p.add_argument("--seed", type=int, default=0, help="seed of the world's noise and the operator")
    p.add_argument(
        "--autopilot-start-mode",
        default=None,
        metavar="MODE",
        help="PX4 mode the emulated autopilot starts in (default: as the scenario's sim.autopilot.start: "
        "POSCTL on the ground, OFFBOARD in the air)",
    )
    p.add_argument("--natnet-version", default="4.1", metavar="V", help="NatNet framing: 4.1 or 3.1")
    p.add_argument(
        "--truth-out",
        type=Path,
        default=None,
        metavar="TRUTH.mcap",
        help="also record the world's /sim/truth (UAM, plug, operator phase) to this MCAP",
    )
    p.add_argument("--truth-hz", type=float, default=50.0, help="rate of --truth-out [Hz] (default 50)")
    p.add_argument(
        "--ephemeral-ports",
        action="store_true",
        help="NatNet on free ports instead of Motive's 1510/1511 (several rehearsals on one machine)",
    )
    _add_config_args(p)

    p = sub.add_parser("probe", help="read-only look at a device: servos, autopilot or mocap")
    probe = p.add_subparsers(dest="what", metavar="DEVICE", required=True)
    q = probe.add_parser("servos", help="find the Dynamixel servos on a port (never writes)")
    q.add_argument("--port", required=True, metavar="PORT", help="serial port, e.g. /dev/ttyUSB0")
    q.add_argument("--baud-rate", type=int, default=None, metavar="N", help="default: the config's")
    q.add_argument(
        "--ids", type=_id_list, default=None, metavar="1-10", help="ids to ping (default: broadcast)"
    )
    q.add_argument("--scan-baud", action="store_true", help="try the standard rates (factory: 57600)")
    q.add_argument("--json", action="store_true")
    _add_config_args(q)
    q = probe.add_parser("autopilot", help="who answers at a MAVLink URL (PX4, mode, failsafe)")
    q.add_argument(
        "--url", required=True, metavar="URL", help="e.g. udpin:0.0.0.0:14540, /dev/ttyACM0,921600"
    )
    q.add_argument("--timeout-s", type=float, default=5.0, metavar="S")
    q.add_argument("--json", action="store_true")
    _add_config_args(q)
    q = probe.add_parser("mocap", help="the Motive server's versions, frame rate and rigid bodies")
    q.add_argument("--server", required=True, metavar="ADDR")
    q.add_argument("--local", default=None, metavar="ADDR")
    q.add_argument("--connection", choices=["unicast", "multicast"], default="multicast")
    q.add_argument("--command-port", type=int, default=1510, metavar="N")
    q.add_argument("--data-port", type=int, default=1511, metavar="N")
    q.add_argument("--seconds", type=float, default=2.0, metavar="S")
    q.add_argument("--json", action="store_true")
    _add_config_args(q)

    p = sub.add_parser("calibrate", help="record the haptic device's joint ranges and home pose")
    cal = p.add_subparsers(dest="what", metavar="DEVICE", required=True)
    q = cal.add_parser("haptic", help="torque off; move the device through its range, then set it home")
    q.add_argument("--port", required=True, metavar="PORT")
    q.add_argument(
        "--out", required=True, type=Path, metavar="SITE.yaml", help="site config overlay to write"
    )
    _add_config_args(q)

    p = sub.add_parser("plot", help="PNG figures like the paper's from a recording")
    p.add_argument("run", type=Path, metavar="RUN.mcap")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument(
        "--compare",
        type=Path,
        nargs="+",
        default=None,
        metavar="OTHER.mcap",
        help="also plot the comparison with these recordings (one figure, every run)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return EXIT_USAGE
    handler = _VERBS[args.verb]
    from teleopd.record.logs import configure_logging

    # Logs go to stderr (stdout carries the verb's output, e.g. --json); the long-running verbs log
    # their progress, the others only what goes wrong.
    long_running = args.verb in ("run", "sim", "emulate")
    configure_logging("debug" if args.debug else ("info" if long_running else "warning"))
    try:
        return handler(args)
    except ConfigError as exc:
        for line in exc.problems:
            print(f"error: {line}", file=sys.stderr)
        print(
            "hint: `teleopd check-config FILE` lists every problem; config/default.yaml documents each key",
            file=sys.stderr,
        )
        if args.debug:
            raise
        return EXIT_PROBLEM
    except TeleopdError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if args.debug:
            raise
        return EXIT_RUNTIME
    except _UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (`teleopd report RUN | head`): nothing is wrong. Point stdout at
        # /dev/null so the interpreter's final flush does not fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # an unexpected failure: the daemon already went through its safe stop
        if args.debug:
            raise
        leaf = exc
        while isinstance(leaf, BaseExceptionGroup) and leaf.exceptions:
            leaf = leaf.exceptions[0]  # type: ignore[assignment]
        print(f"error: unexpected {type(leaf).__name__}: {leaf}", file=sys.stderr)
        print(
            "hint: this is a bug in teleopd; rerun with --debug for the traceback and report it",
            file=sys.stderr,
        )
        return EXIT_RUNTIME


def _cmd_check_config(args: argparse.Namespace) -> int:
    from teleopd.wiring import build_params

    raw = load_raw([*args.file, *args.config], args.overrides)
    build_params(raw)  # builds every law's params and the simulated world's: all problems surface
    print(
        f"# resolved from: {', '.join(str(f) for f in raw.files)}"
        + (f" + {len(args.overrides)} --set" if args.overrides else "")
    )
    print(dump_yaml(raw), end="")
    return EXIT_OK


def _progress_printer(total_s: float) -> Any:
    start = time.monotonic()
    is_tty = sys.stderr.isatty()

    def show(t: float) -> None:
        if not is_tty:
            return
        frac = min(1.0, t / total_s) if total_s > 0 else 1.0
        bar = "#" * int(frac * 30)
        wall = time.monotonic() - start
        speed = t / wall if wall > 0 else 0.0
        sys.stderr.write(f"\r[{bar:<30}] {t:6.1f}/{total_s:.1f} s sim  x{speed:5.1f} real time")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _cmd_sim(args: argparse.Namespace) -> int:
    from teleopd.runner import run_simulation

    scenario = resolve_scenario(args.scenario)
    overrides = list(args.overrides)
    if args.mode:
        overrides.append(f"mode={args.mode}")
    out = args.out
    result = run_simulation(
        scenario=scenario,
        config_files=args.config,
        overrides=overrides,
        out=out,
        seed=args.seed,
        duration_s=args.duration,
        realtime=args.realtime,
        progress=None if args.no_progress else _progress_printer,
    )
    print(
        f"recorded {result.path} ({result.sim_duration_s:.1f} s simulated in {result.wall_s:.2f} s wall, "
        f"x{result.sim_duration_s / max(result.wall_s, 1e-9):.1f} real time)"
    )
    return EXIT_OK


def _stop_on_signals(stop: Any) -> None:
    """The first SIGINT or SIGTERM calls ``stop`` (on the running loop); from then on both are ignored
    until the process exits, so a second one (a double Ctrl-C) can neither cut the safe stop short nor,
    arriving after the loop has closed and handed SIGINT back to Python, turn the clean exit 0 into a
    KeyboardInterrupt (measured: exit -2 when the second SIGINT came 0.15-0.5 s after the first)."""
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM)

    def first_signal() -> None:
        for sig in signals:
            loop.remove_signal_handler(sig)
            signal.signal(sig, signal.SIG_IGN)
        stop()

    for sig in signals:
        loop.add_signal_handler(sig, first_signal)


def _cmd_run(args: argparse.Namespace) -> int:
    from teleopd.runner import run_daemon

    result = run_daemon(
        config_files=args.config,
        overrides=args.overrides,
        out=args.out,
        seed=args.seed,
        duration_s=args.duration,
        install_signals=_stop_on_signals,
        console_script=args.console_script,
    )
    print(f"stopped; recording finished: {result.path}")
    return EXIT_OK


def _sweep_progress_printer() -> Any:
    is_tty = sys.stderr.isatty()
    last = [0.0]

    def show(p: Any) -> None:
        now = time.monotonic()
        finished = p.done >= p.total
        if not is_tty and not finished and now - last[0] < 30.0:
            return
        last[0] = now
        eta = p.eta_s()
        eta_text = "--:--:--" if eta is None else time.strftime("%H:%M:%S", time.gmtime(eta))
        frac = p.done / p.total if p.total else 1.0
        line = f"[{'#' * int(frac * 30):<30}] {p.done}/{p.total} runs, {p.failed} failed, ETA {eta_text}"
        sys.stderr.write(f"\r{line}" if is_tty else f"{line}\n")
        if is_tty and finished:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return show


def _cmd_sweep(args: argparse.Namespace) -> int:
    import os

    from teleopd.study.spec import load_spec
    from teleopd.study.sweep import SweepOptions, run_sweep

    spec = load_spec(args.spec)  # every problem of the spec before any run
    options = SweepOptions(
        workers=args.workers if args.workers is not None else max(1, os.cpu_count() or 1),
        backend=args.backend,
        ray_address=args.ray_address,
        resume=args.resume,
        keep_recordings=args.keep_recordings,
        run_timeout_s=args.run_timeout_s,
    )
    stop = {"signal": 0}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["signal"] = signum
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second one must not cut the tidy stop short
            signal.signal(sig, signal.SIG_IGN)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        outcome = run_sweep(
            spec,
            args.out,
            options,
            should_stop=lambda: stop["signal"] != 0,
            on_progress=None if args.no_progress else _sweep_progress_printer(),
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(
        f"{outcome.done}/{outcome.total} rows in {outcome.out_dir / 'results.csv'} ({outcome.failed} failed) "
        f"in {outcome.wall_s:.1f} s"
    )
    if not outcome.complete:
        print(f"stopped before the end: `teleopd sweep {args.spec} --out {args.out} --resume` flies the rest")
        return 128 + stop["signal"] if stop["signal"] else EXIT_PROBLEM
    return EXIT_OK


def _cmd_sweep_report(args: argparse.Namespace) -> int:
    from teleopd.study.report import (
        format_sensitivity_markdown,
        format_table,
        load_sweep,
        write_report,
    )

    sweep = load_sweep(args.dir)
    figures, fits, written, notes = write_report(sweep, args.out if args.out is not None else args.dir)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        print(format_table(figures))
        print()
        print(format_sensitivity_markdown(fits))
        for note in notes:
            print(f"note: {note}")
        for path in written:
            print(path)
    return EXIT_OK


def _cmd_report(args: argparse.Namespace) -> int:
    from teleopd.record.reader import read_run
    from teleopd.report import compute_report, format_report, report_to_dict

    path = args.run
    if args.recover is not None:
        from teleopd.record.recover import recover_recording

        dst = path.with_suffix(".recovered.mcap") if args.recover is True else Path(args.recover)
        rec = recover_recording(path, dst)
        print(
            f"recovered {sum(rec.messages_by_topic.values())} messages into {dst}"
            + (" (the original was cut short)" if rec.truncated else ""),
            file=sys.stderr,
        )
        path = dst
    r = compute_report(read_run(path))
    if args.json:
        print(json.dumps(report_to_dict(r), indent=2))
    else:
        print(format_report(r))
    return EXIT_OK


def _cmd_compare(args: argparse.Namespace) -> int:
    from teleopd.record.reader import read_run
    from teleopd.report import compute_report, format_comparisons, report_to_dict

    reports = [compute_report(read_run(path)) for path in (args.a, args.b, *args.more)]
    if args.json:
        if len(reports) == 2:
            print(json.dumps({"a": report_to_dict(reports[0]), "b": report_to_dict(reports[1])}, indent=2))
        else:
            print(json.dumps({"runs": [report_to_dict(r) for r in reports]}, indent=2))
    else:
        print(format_comparisons(reports))
    return EXIT_OK


def _cmd_plot(args: argparse.Namespace) -> int:
    from teleopd.plot import plot_comparisons, plot_run
    from teleopd.record.reader import read_run

    run = read_run(args.run)
    paths = plot_run(run, args.out)
    if args.compare is not None:
        paths += plot_comparisons([run, *(read_run(p) for p in args.compare)], args.out)
    for p in paths:
        print(p)
    return EXIT_OK


def _cmd_replay(args: argparse.Namespace) -> int:
    from teleopd.record.reader import read_run
    from teleopd.replay import format_replay, replay, replay_to_dict

    result = replay(read_run(args.run), args.overrides)
    if args.json:
        print(json.dumps(replay_to_dict(result), indent=2))
    else:
        print(format_replay(result))
    return EXIT_OK


# --- the service verbs ---------------------------------------------------------------------------
CLIENT_SERVICE_KEYS = ("control_socket", "stop_timeout_s")
"""The only keys the client verbs (status, ctl, stop, console) need: where the socket is, how long `stop`
waits. They read these alone when the rest of the config is invalid (issue 13: an operator must still
reach the daemon to land or stop it after editing the site file into an invalid state)."""

_CLIENT_PROBLEMS_SHOWN = 3
"""Problems of the rest of the config a client verb prints (check-config lists them all)."""


def _service_config(args: argparse.Namespace) -> Any:
    """The ``service`` section of the resolved config (defaults + --config + --set), for the client verbs
    (see :data:`CLIENT_SERVICE_KEYS`) tolerant of problems elsewhere in the config."""
    cached = getattr(args, "_client_service", None)
    if cached is None:
        cached = args._client_service = _client_service_config(args)
    return cached


def _client_service_config(args: argparse.Namespace) -> dict[str, Any]:
    """The service keys a client verb needs. The whole config first (so a valid file behaves exactly as
    before); when it is invalid, a warning on stderr naming its problems, then only those keys: each
    read from the defaults, the --config files (those that parse) and the --set options that name it,
    validated alone.

    A service key set to an invalid value fails (ConfigError naming it and the source): that socket was
    meant, another one could be another daemon's. A --config file that cannot be read at all (missing,
    malformed YAML) may or may not set the socket: the defaults' rule then applies, with a warning naming
    the socket used and how to give it (``--set service.control_socket=PATH``); a wrong guess reaches no
    daemon (the request's "is teleopd running?" error) unless a second daemon listens at the default.
    """
    from teleopd.config import _read_yaml, parse_set_option

    try:
        return dict(load_raw(list(args.config), list(args.overrides)).values["service"])
    except ConfigError as exc:
        problems = exc.problems
    verb = f"teleopd {args.verb}"
    found: dict[str, tuple[Any, str]] = {}  # key -> (value, where it was set)
    unreadable: list[str] = []
    for path in args.config:
        try:
            data = _read_yaml(Path(path))
        except ConfigError as exc:
            unreadable += exc.problems
            continue
        section = data.get("service")
        if isinstance(section, dict):
            for key in CLIENT_SERVICE_KEYS:
                if key in section:
                    found[key] = (section[key], str(path))
        elif section is not None:
            raise ConfigError([f"{path}: service: found {section!r}, expected a mapping of keys"])
    for option in args.overrides:
        name = option.partition("=")[0].strip()
        if name != "service" and not any(name == f"service.{k}" for k in CLIENT_SERVICE_KEYS):
            continue
        key, value = parse_set_option(option)  # (a malformed one of these keys: its error, clearly)
        if key == "service":
            if not isinstance(value, dict):
                raise ConfigError([f"--set service: found {value!r}, expected a mapping of keys"])
            for k in CLIENT_SERVICE_KEYS:
                if k in value:
                    found[k] = (value[k], "--set service")
        else:
            found[key.removeprefix("service.")] = (value, f"--set {key}")
    service = dict(load_raw().values["service"])
    for key, (value, source) in found.items():
        try:
            service[key] = load_raw((), [f"service.{key}={json.dumps(value)}"]).values["service"][key]
        except (ConfigError, TypeError, ValueError) as exc:
            detail = exc.problems if isinstance(exc, ConfigError) else [f"found {value!r}"]
            raise ConfigError(
                [line.replace(f"--set service.{key}", source) for line in detail]
                + [f"`{verb}` needs service.{key}: fix it in {source}, or give it with --set service.{key}="]
            ) from None
    # (the service keys are readable: now the warning; had they not been, the error alone)
    for line in problems[:_CLIENT_PROBLEMS_SHOWN]:
        print(f"warning: {line}", file=sys.stderr)
    if len(problems) > _CLIENT_PROBLEMS_SHOWN:
        more = len(problems) - _CLIENT_PROBLEMS_SHOWN
        print(f"warning: ... and {more} more (`teleopd check-config` lists them)", file=sys.stderr)
    keys = ", ".join(f"service.{k}" for k in CLIENT_SERVICE_KEYS)
    print(f"warning: the config is invalid; `{verb}` goes on with only {keys}", file=sys.stderr)
    if unreadable and "control_socket" not in found:
        import os

        from teleopd.service.client import default_socket_path

        socket_path = default_socket_path(os.environ, service["control_socket"] or None)
        print(
            f"warning: {unreadable[0]}; it may set service.control_socket: using {socket_path} "
            "(give the socket with --set service.control_socket=PATH)",
            file=sys.stderr,
        )
    return service


def _socket_path(args: argparse.Namespace) -> Path:
    import os

    from teleopd.service.client import default_socket_path

    return default_socket_path(os.environ, _service_config(args)["control_socket"] or None)


def _cmd_start(args: argparse.Namespace) -> int:
    from teleopd.service.launcher import start_background

    # (strict: the daemon it starts needs the whole config valid; the client verbs tolerate the rest)
    service = load_raw(list(args.config), list(args.overrides)).values["service"]
    socket_path = _socket_path(args)
    log_path = args.log if args.log is not None else socket_path.parent / "teleopd.log"
    argv = [sys.executable, "-m", "teleopd", "run", "--seed", str(args.seed)]
    for f in args.config:
        argv += ["--config", str(Path(f).resolve())]
    for o in args.overrides:
        argv += ["--set", o]
    pid = start_background(argv, socket_path, log_path, service["start_timeout_s"])
    print(f"teleopd running (pid {pid}); control socket {socket_path}; log {log_path}")
    return EXIT_OK


def _cmd_stop(args: argparse.Namespace) -> int:
    from teleopd.service.launcher import stop_daemon

    reply = stop_daemon(_socket_path(args), _service_config(args)["stop_timeout_s"])
    recording = reply.get("recording") or {}
    print("teleopd stopped" + (f"; recording finished: {recording['path']}" if recording.get("path") else ""))
    return EXIT_OK


def _request(args: argparse.Namespace, command: str, payload: dict[str, Any] | None = None) -> dict[str, Any]:
    from teleopd.messages import COMMAND_TIMEOUT_S  # (not teleopd.daemon: a second of imports)
    from teleopd.service.client import request

    # (an autopilot command may take the daemon up to COMMAND_TIMEOUT_S: wait a little longer)
    return request(_socket_path(args), command, payload or {}, timeout_s=COMMAND_TIMEOUT_S + 5.0)


def _cmd_status(args: argparse.Namespace) -> int:
    reply = _request(args, "status")
    if not reply.get("ok", False):
        print(f"error: {reply.get('error', reply)}", file=sys.stderr)
        return EXIT_PROBLEM
    if args.json:
        print(json.dumps(reply, indent=2))
    else:
        from teleopd.service.console import render_status

        print("\n".join(render_status(reply, 100)))
    return EXIT_OK


def _ctl_payload(args: argparse.Namespace) -> dict[str, Any]:
    command, value = args.command, args.value
    if command == "set_mode":
        if value not in ("baseline", "proposed"):
            raise _UsageError("set_mode needs baseline or proposed, e.g. `teleopd ctl set_mode proposed`")
        return {"mode": value}
    if command == "set_yaw_rate":
        try:
            rate = float(value) if value is not None else math.nan
        except ValueError:
            rate = math.nan
        if not math.isfinite(rate):  # nan, inf, 1e999, a 400-digit number, nothing
            shown = "nothing" if value is None else repr(value if len(value) <= 40 else value[:40] + "...")
            raise _UsageError(
                f"set_yaw_rate needs a finite number [rad/s], found {shown}, "
                "e.g. `teleopd ctl set_yaw_rate 0.2`"
            )
        return {"yaw_rate_rad_s": rate}
    if command == "kill":
        if not args.confirm:
            raise _UsageError("kill stops the motors in flight: repeat it with --confirm")
        return {"confirm": True}
    if value is not None:
        raise _UsageError(f"{command} takes no value (found {value!r})")
    return {}


def _cmd_ctl(args: argparse.Namespace) -> int:
    reply = _request(args, args.command, _ctl_payload(args))
    if args.json:
        print(json.dumps(reply, indent=2))
    elif reply.get("ok", False):
        fields = {k: v for k, v in reply.items() if k != "ok"}
        if args.command == "status":
            from teleopd.service.console import render_status

            print("\n".join(render_status(reply, 100)))
        else:
            print(f"{args.command}: ok" + (f" {json.dumps(fields)}" if fields else ""))
    if not reply.get("ok", False):
        if not args.json:
            print(f"error: {args.command}: {reply.get('error', 'refused')}", file=sys.stderr)
        return EXIT_PROBLEM
    return EXIT_OK


def _cmd_console(args: argparse.Namespace) -> int:
    from teleopd.service.console import run_console

    return run_console(_socket_path(args))


def _cmd_doctor(args: argparse.Namespace) -> int:
    from teleopd.doctor import run_checks

    failed = 0
    for check in run_checks(list(args.config), list(args.overrides)):
        mark = {"ok": "ok  ", "warn": "warn", "fail": "FAIL"}[check.level]
        line = f"[{mark}] {check.name}: {check.detail}"
        if check.fix and check.level != "ok":
            line += f"  -> {check.fix}"
        print(line)
        failed += check.level == "fail"
    print(f"{failed} check(s) failed" if failed else "all checks passed")
    return EXIT_PROBLEM if failed else EXIT_OK


def _cmd_emulate(args: argparse.Namespace) -> int:
    from teleopd.wiring import run_emulators

    devices = args.devices or ["haptic_bus", "arm_bus", "autopilot", "mocap"]
    if not (math.isfinite(args.truth_hz) and args.truth_hz > 0):
        raise _UsageError(f"--truth-hz: found {args.truth_hz}, expected a rate > 0 Hz, e.g. 50")
    for d in devices:
        if d not in ("haptic_bus", "arm_bus", "autopilot", "mocap"):
            raise _UsageError(f"unknown device {d!r}; expected haptic_bus, arm_bus, autopilot or mocap")

    def ready(overrides: dict[str, str]) -> None:
        sets = " ".join(f"--set {k}={v}" for k, v in overrides.items())
        print(f"emulating {', '.join(devices)}; point teleopd at them with:", flush=True)
        print(f"teleopd run {sets}", flush=True)

    run_emulators(
        devices,
        scenario=resolve_scenario(args.scenario),
        config_files=list(args.config),
        overrides=list(args.overrides),
        seed=args.seed,
        options={
            "autopilot": {}
            if args.autopilot_start_mode is None
            else {"start_mode": args.autopilot_start_mode},
            "mocap": {
                "natnet_version": args.natnet_version,
                **({"command_port": 0, "data_port": 0} if args.ephemeral_ports else {}),
            },
        },
        on_ready=ready,
        install_signals=_stop_on_signals,
        truth_out=args.truth_out,
        truth_hz=args.truth_hz,
    )
    return EXIT_OK


class _UsageError(Exception):
    """A verb's arguments are wrong (exit 2)."""


def _id_list(text: str) -> list[int]:
    """``1-10`` or ``1,2,5`` or ``1-4,7`` -> servo ids (0-252)."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            ids += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids such as 1-10 or 1,2,5, found {text!r}") from None
    if not ids or not all(0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"servo ids are 0-252, found {text!r}")
    return ids


def _print_json_or(value: Any, as_json: bool, text: str) -> None:
    print(json.dumps(value, indent=2) if as_json else text)


def _cmd_probe(args: argparse.Namespace) -> int:
    from teleopd import wiring

    if args.what == "servos":
        baud = args.baud_rate
        rows, table = wiring.probe_servos(args.port, baud, args.ids, args.scan_baud)
        _print_json_or(rows, args.json, table)
        return EXIT_OK if rows else EXIT_PROBLEM
    if args.what == "autopilot":
        info = wiring.probe_autopilot(args.url, args.timeout_s)
        _print_json_or(info, args.json, "\n".join(f"{k}: {v}" for k, v in info.items()))
        return EXIT_OK
    info = wiring.probe_mocap(
        args.server, args.local, args.connection, args.command_port, args.data_port, args.seconds
    )
    lines = [f"{k}: {v}" for k, v in info.items() if k != "rigid_bodies"]
    for body in info.get("rigid_bodies", []):  # type: ignore[attr-defined]
        lines.append(f"rigid body {body}")
    _print_json_or(info, args.json, "\n".join(lines))
    return EXIT_OK


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import yaml

    from teleopd import wiring

    def wait_for_range() -> None:
        input(
            "Torque is off. Move every joint (and the gripper) through its whole range, then press Enter... "
        )

    def wait_for_home() -> None:
        input("Now hold the device still at its home pose and press Enter... ")

    overlay = wiring.calibrate_haptic(
        list(args.config), list(args.overrides), args.port, wait_for_range, wait_for_home
    )
    header = (
        f"# teleopd haptic calibration of {args.port}, {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
        "# use it as a site file: teleopd run --config THIS_FILE\n"
    )
    args.out.write_text(header + yaml.safe_dump(overlay, sort_keys=False))
    print(f"wrote {args.out}")
    return EXIT_OK


_VERBS = {
    "start": _cmd_start,
    "stop": _cmd_stop,
    "status": _cmd_status,
    "ctl": _cmd_ctl,
    "console": _cmd_console,
    "doctor": _cmd_doctor,
    "emulate": _cmd_emulate,
    "probe": _cmd_probe,
    "calibrate": _cmd_calibrate,
    "replay": _cmd_replay,
    "check-config": _cmd_check_config,
    "sim": _cmd_sim,
    "sweep": _cmd_sweep,
    "sweep-report": _cmd_sweep_report,
    "run": _cmd_run,
    "report": _cmd_report,
    "compare": _cmd_compare,
    "plot": _cmd_plot,
}


if __name__ == "__main__":
    sys.exit(main())
